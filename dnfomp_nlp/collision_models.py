"""Where the NLP's collision term comes from: a registry of collision models for the NLP planners.

- ``scenario``: the paper's per-plan field ``F(x, y, theta, t)`` (``field.CollisionField``), trained
  around the initial path on the exact labels of this scenario (static map and moving obstacles), and
  refined around each solution that collides. The faithful mode; relearned whenever the world changes.
- ``factored``: a map field for the static map (trained once per map, cached on disk) and the shipped
  pair field for each moving obstacle, whose trajectory enters the NLP as parameters
  (:mod:`dnfomp_nlp.factored`). Nothing is trained per plan; a new schedule changes parameters.

A model builds the NLP, prepares it before each round, adapts after a round whose plan collides
(``adapt`` returns False when it has nothing left to try), and follows a changed world (``retarget``).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from typing import Any

import numpy as np

from dnfomp_nlp import factored
from dnfomp_nlp.geometry import CollisionReport, label_function, moving_focus_poses
from dnfomp_nlp.trajectory import Trajectory
from formulations.nlp import Nlp, build_nlp, n_field_points, structure


class CollisionModel:
    """Interface of a collision model (see the module docstring). ``seconds``: its own training time (s)."""

    name = ""

    def __init__(self) -> None:
        self.seconds = 0.0
        # work that later plans reuse from the disk cache, s by kind ("map_field", "compile")
        self.one_offs: dict[str, float] = {}

    @property
    def one_off_seconds(self) -> float:
        """All of this model's one-offs (s)."""
        return sum(self.one_offs.values())

    def one_off_timings(self) -> dict[str, float]:
        """The one-offs as a plan's timings: ``map_field_one_off``, ``compile_one_off`` (s)."""
        return {f"{kind}_one_off": seconds for kind, seconds in self.one_offs.items()}

    def build(self, problem, config) -> Nlp:
        raise NotImplementedError

    def before_round(self, nlp: Nlp, first: bool) -> Nlp:
        raise NotImplementedError

    def adapt(self, poses: np.ndarray, report: CollisionReport) -> bool:
        raise NotImplementedError

    def accuracy(self, poses: np.ndarray) -> float:
        return math.nan

    def retarget(self, scenario, guarded, route: np.ndarray) -> bool:
        """Follow a changed world (new obstacle predictions); False when the NLP must be rebuilt."""
        raise NotImplementedError

    def fork(self) -> CollisionModel:
        """A copy for a later plan (a replan): adapting or retargeting it leaves this one as it is."""
        twin = copy.copy(self)
        twin.seconds, twin.one_offs = 0.0, {}
        return twin

    @property
    def field(self) -> Any:
        return None


def _timed(model: CollisionModel, fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    model.seconds += time.perf_counter() - t0
    return out


def refine_target(poses: np.ndarray, report: CollisionReport, window_s: float) -> np.ndarray:
    """Where to refine: the whole solution, or its densified stretch around the first collision."""
    if report.first_collision is None or window_s <= 0 or report.first_collision["what"] == "time_order":
        return poses
    dense = Trajectory.from_poses(poses).densified(max_ds=0.5, max_dt=0.05).poses
    near = dense[np.abs(dense[:, 3] - report.first_collision["t"]) <= window_s]
    return near if near.shape[0] >= 2 else poses


class ScenarioField(CollisionModel):
    """The paper's per-plan field, trained on this scenario's exact labels around the initial path."""

    name = "scenario"

    def __init__(self, scenario, guarded, initial: np.ndarray, config, seed: int) -> None:
        from field.training import FieldTrainer

        super().__init__()
        self.config = config
        loop = config.loop
        t0 = time.perf_counter()
        model = config.field.build(scenario, seed)
        focus = moving_focus_poses(scenario, initial) if loop.focus else None
        self.trainer = FieldTrainer(model, label_function(guarded), config.train, seed, focus=focus)
        self.trainer.train_to_accuracy(
            initial, target_accuracy=loop.target_accuracy, max_steps=loop.train_max_steps
        )
        self.seconds += time.perf_counter() - t0

    @property
    def field(self):
        return self.trainer.model

    def _export(self, k: int):
        from field.export import to_casadi

        loop = self.config.loop
        if not k:
            return None
        return to_casadi(self.trainer.model, k, form=loop.field_form, smooth_relu=loop.smooth_relu)

    def build(self, problem, config) -> Nlp:
        return build_nlp(
            problem, config.weights, self._export(n_field_points(problem, config.nlp)), config.nlp
        )

    def before_round(self, nlp: Nlp, first: bool) -> Nlp:
        from field.export import refresh_casadi

        if first or nlp.field_fn is None:
            return nlp
        if self.config.loop.field_form == "fast":  # the weights into the same export: same NLP and solver
            refresh_casadi(nlp.field_fn, self.trainer.model)
            return nlp
        return nlp.with_field(self._export(nlp.n_field_points))

    def fork(self) -> CollisionModel:
        twin = super().fork()
        twin._shared_trainer = True  # copied on its first change
        return twin

    def _own_trainer(self) -> None:
        if getattr(self, "_shared_trainer", False):
            self.trainer = copy.deepcopy(self.trainer)
            self._shared_trainer = False

    def adapt(self, poses: np.ndarray, report: CollisionReport) -> bool:
        steps = self.config.loop.refine_steps
        if steps > 0:
            self._own_trainer()
            _timed(
                self,
                self.trainer.refine,
                refine_target(poses, report, self.config.loop.focus_window_s),
                steps,
            )
        return True

    def accuracy(self, poses: np.ndarray) -> float:
        return float(self.trainer.evaluate(poses)["accuracy"])

    def retarget(self, scenario, guarded, route: np.ndarray) -> bool:
        """The field refined on the new labels (a forked model's trainer is copied first)."""
        t0 = time.perf_counter()
        self._own_trainer()
        self.trainer.label_fn = label_function(guarded)
        if self.config.loop.focus:
            self.trainer.focus = moving_focus_poses(scenario, route)
        steps = self.config.loop.replan_refine_steps
        if steps > 0:
            self.trainer.refine(route, steps)
        self.seconds += time.perf_counter() - t0
        return True


class FactoredField(CollisionModel):
    """The map field (cached per map) and the shipped pair field per moving obstacle (NLP parameters)."""

    name = "factored"

    def __init__(self, scenario, guarded, initial: np.ndarray, config, seed: int) -> None:
        from field.pair import load_pair_field

        super().__init__()
        self.config, self.fc = config, config.factored
        t0 = time.perf_counter()
        cached = factored.map_field_for(guarded, self.fc)
        self.map_field = cached.model
        self.map_report = dict(cached.meta) if cached.meta else {}
        self.map_loaded = bool(cached.loaded)
        self.map_path = str(cached.path) if cached.path is not None else None
        map_config = self.map_report.get("config", {})
        # m per logit unit of a distance-like map field (0: a classifier, no margin knob)
        self.map_tau = float(map_config.get("tau", 0.0)) if map_config.get("loss") == "distance" else 0.0
        elapsed = time.perf_counter() - t0
        if self.map_loaded:
            self.seconds += elapsed
        else:
            self.one_offs["map_field"] = elapsed
        self.pair_field = load_pair_field(self.fc.pair_path)
        self.ego_size = (guarded.ego.length, guarded.ego.width)
        self.grid = factored.obstacle_grid(scenario, self.fc)
        self._set_world(scenario, initial)
        self.n_slots = max(1, len(self.slots)) if scenario.moving_obstacles else 0
        self.escaping = False  # a round collided: the rounds after it use fc.escape_softplus_beta
        self._config = config

    def _set_world(self, scenario, route: np.ndarray) -> None:
        self.scenario = scenario
        self.slots = factored.select_obstacles(scenario, route, self.fc)
        self.growth = {i: 0.0 for i in self.slots}  # m added to each side of an obstacle that was hit
        self.map_growth = 0.0  # m of extra margin to the static map after a static collision

    def params(self) -> np.ndarray:
        obstacles = []
        for i in self.slots:
            ob = self.scenario.moving_obstacles[i]
            g = self.growth[i]
            obstacles.append(
                dataclasses.replace(ob, length=ob.length + 2 * g, width=ob.width + 2 * g) if g else ob
            )
        offset = self.map_growth / self.map_tau if self.map_tau else 0.0
        return np.concatenate([[offset], factored.slot_params(obstacles, self.n_slots, self.grid)])

    @property
    def field(self):
        return self.map_field

    def _beta(self) -> float | None:
        """The collision penalty's softplus beta now (None: the method's weights.softplus_beta)."""
        if self.escaping and self.fc.escape_softplus_beta is not None:
            return self.fc.escape_softplus_beta
        return self.fc.softplus_beta

    def build(self, problem, config) -> Nlp:
        """The NLP for ``problem``: from the process's cache of built factored NLPs when one with the
        same map field file, pair field, structure, slots, obstacle grid and configuration exists (a new
        problem and obstacle trajectories are parameters and bounds), else built and cached."""
        if config.nlp.collision != "penalty":
            raise ValueError("the factored collision model supports nlp.collision='penalty' only")
        self._config = config
        key = None
        if self.map_path is not None:  # a field that is not in the file cache has no stable identity
            key = (
                self.map_path,
                self.fc,
                config.weights,
                config.nlp,
                structure(problem),
                self.n_slots,
                tuple(self.grid.tolist()),
                self.ego_size,
                self._beta(),
            )
            nlp = factored.cached_nlp(key)
            if nlp is not None:
                return nlp.with_problem(problem).with_field_params(self.params())
        nlp = self._build(problem, config)
        if key is not None:
            factored.cache_nlp(key, nlp)
        return nlp

    def _build(self, problem, config) -> Nlp:
        from field.export import to_casadi

        k = n_field_points(problem, config.nlp)
        if self.fc.field_form == "callback":  # one numpy callback, its own Hessian blocks
            fn = factored.field_callback(
                self.map_field, self.pair_field, k, self.n_slots, self.grid, self.ego_size, self.fc
            )
        else:
            map_fn = to_casadi(self.map_field, k)
            pair_fn = (
                to_casadi(self.pair_field, k * self.n_slots, n_var=3) if self.n_slots else None
            )  # sizes: parameters
            fn = factored.field_function(map_fn, pair_fn, k, self.n_slots, self.grid, self.ego_size, self.fc)
        weights = config.weights
        if self._beta() is not None:
            weights = dataclasses.replace(weights, softplus_beta=self._beta())
        analytic, seconds = factored.analytic_part(problem, weights, config.nlp, self.fc)
        if seconds:
            self.one_offs["compile"] = self.one_offs.get("compile", 0.0) + seconds
        return build_nlp(problem, weights, fn, config.nlp, analytic=analytic, field_params=self.params())

    def before_round(self, nlp: Nlp, first: bool) -> Nlp:
        beta = self._beta()
        if beta is not None and nlp.weights.softplus_beta != beta:  # switched after a collision
            return self.build(nlp.problem, self._config)  # the same NLP with the wider penalty
        return nlp.with_field_params(self.params())

    def adapt(self, poses: np.ndarray, report: CollisionReport) -> bool:
        """A plan that hit obstacle i: grow obstacle i by 0.25 m per side (at most 1 m) and solve again.

        A plan that hit the static map: with a distance-like map field (logit about -sd / tau), raise
        its logits by 0.25 m / tau (at most 1 m), a margin of about 0.25 m more; a classifier map field
        has no such knob (False: the collision is reported as it is). The first collision also switches
        the penalty to ``escape_softplus_beta`` for the rounds that follow (``FactoredConfig``).
        """
        what = (report.first_collision or {}).get("what", "")
        switched = not self.escaping and self.fc.escape_softplus_beta not in (None, self.fc.softplus_beta)
        if switched:  # the rounds from now on use the wider penalty (and the growth below)
            self.escaping = True
        return self._grow(what) or switched

    def _grow(self, what: str) -> bool:
        """Grow what was hit (see ``adapt``); False when it is at its limit or cannot grow."""
        if not what.startswith("moving:"):
            if not self.map_tau or self.map_growth >= 1.0:
                return False
            self.map_growth += 0.25
            return True
        i = int(what.split(":")[1])
        if i not in self.growth or self.growth[i] >= 1.0:
            return False
        self.growth[i] += 0.25
        return True

    def fork(self) -> CollisionModel:
        twin = super().fork()
        twin.growth = dict(self.growth)
        return twin

    def retarget(self, scenario, guarded, route: np.ndarray) -> bool:
        self._set_world(scenario, route)
        return len(self.slots) <= self.n_slots and (self.n_slots > 0 or not self.slots)


COLLISION_MODELS: dict[str, type[CollisionModel]] = {"scenario": ScenarioField, "factored": FactoredField}
