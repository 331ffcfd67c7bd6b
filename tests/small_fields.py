"""Settings shared by tests that plan with the factored field on a map of their own."""

#: a map field small enough to train in a few seconds (the default trains about a minute per map)
SMALL_MAP_FIELD = {
    "factored.map.steps": 150,
    "factored.map.batch": 512,
    "factored.map.n_boundary_set": 10_000,
    "factored.map.n_uniform_set": 5_000,
    "factored.map.pool_size": 5_000,
    "factored.map.n_heldout": 1_000,
    "factored.map.n_heldout_boundary": 1_000,
}
