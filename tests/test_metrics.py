import numpy as np

from dnfomp_nlp.metrics import path_metrics
from dnfomp_nlp.trajectory import Trajectory


def test_straight_line():
    x = np.linspace(0.0, 120.0, 61)
    m = path_metrics(Trajectory(x, 0.5 * x, np.full(x.size, np.arctan(0.5)), x / 10.0), desired_speed=10.0)
    assert np.isclose(m["length"], 120.0 * np.hypot(1, 0.5))
    assert m["cusps"] == 0 and m["max_curvature"] < 1e-9 and m["normalized_curvature"] < 1e-6
    assert m["aol"] < 1e-12
    assert np.isclose(m["duration"], 12.0) and np.isclose(m["mean_speed"], m["length"] / 12.0)
    assert np.isclose(m["max_speed_error"], m["mean_speed"] - 10.0)
    assert np.isnan(path_metrics(Trajectory(x, 0 * x, 0 * x, x + 1))["max_speed_error"])


def test_circular_arc():
    for radius in (6.0, 25.0, 80.0):
        a = np.linspace(0.0, np.pi / 2, 60)
        tr = Trajectory(radius * np.cos(a), radius * np.sin(a), a + np.pi / 2, np.arange(60.0))
        m = path_metrics(tr)
        assert abs(m["max_curvature"] * radius - 1.0) < 0.02
        # normalised curvature integrates k ds = the turned angle, less the tail shorter than
        # one triple (2 x 0.3 m) that the walk leaves out
        assert np.pi / 2 - 0.6 / radius - 0.01 < m["normalized_curvature"] < np.pi / 2 + 0.01
        assert abs(m["aol"] * radius - 1.0) < 0.05
        assert m["cusps"] == 0


def test_reversal_is_one_cusp():
    x = np.concatenate([np.linspace(0, 10, 21), np.linspace(9.5, 3, 14)])
    m = path_metrics(Trajectory(x, np.zeros(x.size), np.zeros(x.size), np.arange(x.size, dtype=float)))
    assert m["cusps"] == 1
    assert np.isclose(m["length"], 17.0)
