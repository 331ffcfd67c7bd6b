"""``python -m compare.run``: every method on the same scenario and seeds, then records, a table, figures.

Example::

    python -m compare.run --scenario crossing                  # default methods, 5 seeds
    python -m compare.run --scenario crossing --quick          # smoke run, well under a minute
    python -m compare.run --scenario my_map.json --methods ipopt,adam --seeds 0,3,7 --out out/

Per scenario the A* start is computed once and handed to every method (``initial=``); every method
trains its own collision field from that start with its own seed. The outputs (results.json,
runs.csv, trace.csv, experiment.json, table.txt and the figures) go to ``--out`` (default
``results/<scenario>/``). Bad input is reported on one stderr line with exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import torch

from compare import figures, records, tables
from dnfomp_nlp.astar import astar_trajectory
from dnfomp_nlp.planning import make_config, plan, problem_from_scenario
from dnfomp_nlp.registry import METHODS
from dnfomp_nlp.scenario import Scenario, load_scenario
from dnfomp_nlp.scenarios import SCENARIOS, random_city
from formulations.problem import trajectory_cost

try:  # the optional OMPL peer registers the method "ompl" only when its bindings import
    from compare import peers_ompl
except ImportError:  # pragma: no cover - peers_ompl itself guards the ompl import
    peers_ompl = None

DEFAULT_METHODS = ("ipopt", "sqp_osqp", "adam", "nfomp")
OPTIONAL_METHODS = {
    "ompl": "the method 'ompl' needs the OMPL bindings: pip install '.[peers]' (PyPI ompl 2.x)",
}
SPECIAL_SCENARIOS = ("random", "all")
DEFAULT_SEEDS = 5
QUICK_N_POSES = 40
#: --quick: smaller iteration budgets, applied only where the method's config has the field (the
#: applied options are printed and recorded in experiment.json)
QUICK_OPTIONS: dict[str, dict[str, Any]] = {
    "ipopt": {"max_iter": 150},
    "sqp_osqp": {"max_iter": 60},
    "adam": {"iterations": 400},
    "nfomp": {"iterations": 400},
    "ompl": {"time_limit": 2.0},
}


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error on one stderr line (exit status 2) instead of usage + error."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def parse_seeds(text: str) -> list[int]:
    """``"5"`` -> seeds 0..4; ``"0,3,7"`` -> those seeds. ValueError on anything else."""
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise ValueError(f"--seeds must be a count (e.g. 5) or a comma list of integers (e.g. 0,3,7), "
                         f"got {text!r}") from None
    if len(values) == 1 and "," not in str(text):
        if values[0] < 1:
            raise ValueError(f"--seeds count must be at least 1, got {values[0]}")
        return list(range(values[0]))
    if not values or any(v < 0 for v in values) or len(set(values)) != len(values):
        raise ValueError(f"--seeds list must hold distinct non-negative integers, got {text!r}")
    return values


def parse_methods(text: str) -> list[str]:
    """A comma list of registered method names; ValueError naming the known ones otherwise."""
    names = [p.strip() for p in str(text).split(",") if p.strip()]
    if not names:
        raise ValueError("--methods needs at least one method name")
    for name in names:
        if name not in METHODS:
            if name in OPTIONAL_METHODS:
                raise ValueError(OPTIONAL_METHODS[name])
            raise ValueError(f"unknown method {name!r}; known methods: {', '.join(sorted(METHODS))}")
    if len(set(names)) != len(names):
        raise ValueError(f"--methods lists a method twice: {text!r}")
    return names


def parse_settings(items: Sequence[str], methods: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``--set METHOD.KEY=VALUE`` items -> {method: {key: value}}; VALUE is read as JSON, else a string."""
    out: dict[str, dict[str, Any]] = {m: {} for m in methods}
    for item in items:
        target, sep, raw = item.partition("=")
        method, dot, key = target.partition(".")
        if not sep or not dot or not key:
            raise ValueError(f"--set expects METHOD.KEY=VALUE, got {item!r}")
        if method not in out:
            raise ValueError(f"--set {item!r}: method {method!r} is not among --methods "
                             f"({', '.join(methods)})")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out[method][key] = value
    return out


def build_parser() -> argparse.ArgumentParser:
    scenario_names = [*SCENARIOS, *SPECIAL_SCENARIOS]
    available = [m for m in DEFAULT_METHODS if m in METHODS]
    p = _Parser(
        prog="python -m compare.run",
        description="Run planning methods side by side on one scenario and seeds; write records, "
                    "a Table III-like summary and figures.",
    )
    p.add_argument("--scenario", required=True,
                   help=f"{', '.join(scenario_names)} ('random' = random_city(seed) per seed, 'all' = "
                        "every built-in), or a scenario .json / CommonRoad .xml path")
    p.add_argument("--methods", type=str, default=",".join(available),
                   help=f"comma list of methods (registered: {', '.join(sorted(METHODS))}; default "
                        f"{','.join(available)})")
    p.add_argument("--seeds", type=str, default=None,
                   help=f"a count (seeds 0..n-1) or a comma list (default {DEFAULT_SEEDS}; 1 with --quick)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default results/<scenario>/)")
    p.add_argument("--quick", action="store_true",
                   help=f"smoke run: 1 seed, {QUICK_N_POSES} poses, smaller iteration budgets")
    p.add_argument("--animate", action="store_true",
                   help="also write a GIF of the ego cars and the moving car")
    p.add_argument("--drive", action="store_true",
                   help="also drive every plan in the kinematic simulation (drive metrics, Fig. 4 plot)")
    p.add_argument("--n-poses", type=int, default=None,
                   help=f"poses per trajectory (default 100; {QUICK_N_POSES} with --quick)")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="METHOD.KEY=VALUE",
                   help="a method config option, e.g. --set ipopt.max_iter=100 (repeatable)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    return p


# ----------------------------------------------------------------------------- the work
@dataclass(frozen=True)
class Job:
    """One output folder: a label and the scenario each seed is planned on."""

    label: str
    scenario_for: Callable[[int], Scenario]
    shared: bool  # True when every seed uses the same scenario


def jobs_for(arg: str) -> list[Job]:
    """The jobs of ``--scenario``; ValueError / OSError for a bad name or file."""
    if arg == "all":
        return [_fixed_job(name, SCENARIOS[name]()) for name in SCENARIOS]
    if arg == "random":
        return [Job("random", random_city, shared=False)]
    scenario = load_scenario(arg)
    label = arg if arg in SCENARIOS else Path(arg).stem
    return [_fixed_job(label, scenario)]


def _fixed_job(label: str, scenario: Scenario) -> Job:
    return Job(label, lambda _seed: scenario, shared=True)


@dataclass
class Settings:
    methods: list[str]
    seeds: list[int]
    n_poses: int
    options: dict[str, dict[str, Any]]
    quick: bool
    animate: bool
    drive: bool


def resolve_settings(args: argparse.Namespace) -> Settings:
    """Validated settings from the parsed arguments (ValueError on bad input)."""
    methods = parse_methods(args.methods)
    if args.seeds is not None:
        seeds = parse_seeds(args.seeds)
    else:
        seeds = list(range(1 if args.quick else DEFAULT_SEEDS))
    n_poses = args.n_poses if args.n_poses is not None else (QUICK_N_POSES if args.quick else 100)
    if n_poses < 3:
        raise ValueError(f"--n-poses must be at least 3, got {n_poses}")
    if args.threads < 1:
        raise ValueError(f"--threads must be at least 1, got {args.threads}")
    options = parse_settings(args.settings, methods)
    if args.quick:
        for m in methods:
            names = {f.name for f in dataclasses.fields(METHODS[m].config_cls)}
            quick = {k: v for k, v in QUICK_OPTIONS.get(m, {}).items() if k in names}
            options[m] = {**quick, **options[m]}
    for m in methods:
        make_config(m, options[m])  # unknown or invalid options fail here, before anything runs
    return Settings(methods, seeds, n_poses, options, args.quick, args.animate, args.drive)


def _progress(total: int):
    """A tqdm bar on a terminal, else a no-op with the same interface."""
    if sys.stderr.isatty():
        from tqdm import tqdm

        return tqdm(total=total, unit="run", file=sys.stderr)
    return _NoBar()


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def set_description(self, text: str) -> None:
        pass

    def close(self) -> None:
        pass


@dataclass
class JobOutput:
    scenarios: dict[str, Scenario]
    records: list[dict[str, Any]]
    traces: list[dict[str, Any]]
    results: dict[tuple[str, int], Any]  # (method, seed) -> PlanResult, for the field figure
    initials: dict[str, Any]
    astar_seconds: dict[str, float]


def run_job(job: Job, s: Settings) -> JobOutput:
    """Every (method, seed) of one job; a run that raises becomes a record with status 'error'."""
    out = JobOutput({}, [], [], {}, {}, {})
    bar = _progress(len(s.methods) * len(s.seeds))
    try:
        for seed in s.seeds:
            try:
                scenario = job.scenario_for(seed)
                if scenario.name not in out.initials:
                    t0 = time.perf_counter()
                    out.initials[scenario.name] = astar_trajectory(scenario, n_poses=s.n_poses)
                    out.astar_seconds[scenario.name] = time.perf_counter() - t0
                    out.scenarios[scenario.name] = scenario
            except ValueError as err:  # no layout or no A* route: every method fails on this seed
                for method in s.methods:
                    out.records.append(records.failed_record(job.label, method, seed, err))
                    bar.update()
                continue
            for method in s.methods:
                bar.set_description(f"{job.label}: {method} seed {seed}")
                out.records.append(_one_run(scenario, method, seed, s, out))
                bar.update()
    finally:
        bar.close()
    return out


def _one_run(scenario: Scenario, method: str, seed: int, s: Settings, out: JobOutput) -> dict[str, Any]:
    try:
        result = plan(scenario, method, seed, n_poses=s.n_poses, initial=out.initials[scenario.name],
                      **s.options[method])
    except Exception as err:  # noqa: BLE001 - the harness records any failure of a method and goes on
        return records.failed_record(scenario.name, method, seed, err)
    cost = trajectory_cost(result.trajectory.poses, problem_from_scenario(scenario, result.trajectory.n))
    record = records.run_record(result, scenario.name, cost=cost)
    out.traces.extend(records.trace_rows(record, result.trace))
    if (method, seed) not in out.results and seed == s.seeds[0]:
        out.results[(method, seed)] = result
    return record


def add_drives(out: JobOutput, folder: Path) -> Path | None:
    """Drive every run's plan in the kinematic simulation; drive metrics go into the records."""
    from compare import drive as drive_mod

    drives = {}
    for record in out.records:
        if not record.get("trajectory"):
            continue
        scenario = out.scenarios[record["scenario"]]
        from dnfomp_nlp.trajectory import Trajectory

        d, metrics = drive_mod.drive_run(scenario, Trajectory.from_dict(record["trajectory"]))
        record["drive"] = metrics
        drives.setdefault(record["method"], []).append(d)
    if not drives:
        return None
    return drive_mod.plot_acceleration_distribution(drives, folder / "acceleration.png")


def make_figures(job: Job, out: JobOutput, s: Settings, folder: Path) -> list[Path]:
    """The figures of one job (drawn on the first seed's scenario for 'random')."""
    if not out.scenarios:
        return []
    name = next(iter(out.scenarios))
    scenario = out.scenarios[name]
    mine = [r for r in out.records if r["scenario"] == name]
    paths = [figures.plot_paths(scenario, mine, folder / "paths.png", initial=out.initials[name]),
             figures.plot_speeds(scenario, mine, folder / "speeds.png")]
    if out.traces:
        paths.append(figures.plot_convergence(out.traces, folder / "convergence.png", s.methods))
    for method in s.methods:
        result = out.results.get((method, s.seeds[0]))
        if result is not None and result.field is not None and result.scenario == name:
            record = next(r for r in mine if r["method"] == method and r["seed"] == s.seeds[0])
            paths.append(figures.plot_field_slice(scenario, record, result.field, folder / "field_slice.png"))
            break
    if s.animate:
        frames = 40 if s.quick else 80
        paths.append(figures.animate(scenario, mine, folder / "animation.gif", max_frames=frames))
    return paths


def footer(job: Job, out: JobOutput, s: Settings) -> list[str]:
    astar = ", ".join(f"{v:.2f} s" for v in out.astar_seconds.values())
    lines = [
        "time: the method's own time (field training + build + solve + verification), without the shared "
        f"A* start ({astar});",
        "every field-based method trains its own collision field from the same A* start with its own seed; "
        "collision-free is the exact geometry on the densified trajectory, moving car included;",
        "clearance to car: smallest ego-to-moving-car distance over the trajectory (m); "
        "residuals: max over poses; cost: trajectory_cost of the final trajectory (same for every method).",
    ]
    lines += [f"{m}: {METHODS[m].description}" for m in s.methods]
    if not job.shared:
        lines.append("random: each seed plans on its own random_city(seed) map.")
    if s.quick:
        applied = {m: o for m, o in s.options.items() if o}
        lines.append(f"--quick: {s.n_poses} poses, options {applied}")
    return lines


def run(args: argparse.Namespace, argv: Sequence[str], s: Settings, jobs: Sequence[tuple[Job, Path]]) -> int:
    """Run the jobs, write records, table and figures into each job's folder; the exit status."""
    torch.set_num_threads(args.threads)
    any_ok = False
    for job, folder in jobs:
        out = run_job(job, s)
        drive_png = add_drives(out, folder) if s.drive else None
        experiment = records.experiment_record(
            seeds=s.seeds,
            configs={m: dataclasses.asdict(make_config(m, s.options[m])) for m in s.methods},
            settings={"scenario": args.scenario, "job": job.label, "methods": s.methods, "n_poses": s.n_poses,
                      "options": s.options, "quick": s.quick, "astar_seconds": out.astar_seconds,
                      "method_descriptions": {m: METHODS[m].description for m in s.methods}},
            argv=argv,
        )
        written = records.write_all(folder, {k: v.to_dict() for k, v in out.scenarios.items()}, out.records,
                                    out.traces, experiment)
        rows = [records.flat_row(r) for r in out.records]
        text = tables.full_report(rows, f"Scenario '{job.label}'", footer(job, out, s), s.methods)
        (folder / "table.txt").write_text(text + "\n")
        print(text)
        pngs = make_figures(job, out, s, folder)
        if drive_png is not None:
            pngs.append(drive_png)
        print(f"\nwrote {', '.join(p.name for p in [*written.values(), folder / 'table.txt', *pngs])} "
              f"to {folder}/")
        any_ok = any_ok or any(r["status"] != records.ERROR_STATUS for r in out.records)
    if not any_ok:
        print("error: every run raised (see the messages above)", file=sys.stderr)
        return 1
    return 0


def _folder(out: Path | None, job: Job, n_jobs: int) -> Path:
    if out is None:
        return Path("results") / job.label
    return out / job.label if n_jobs > 1 else out


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the exit status (0 ok, 1 every run raised, 2 bad input)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:  # bad input is the user's to fix: one line, exit status 2; anything later is a bug and shows
        s = resolve_settings(args)
        jobs = jobs_for(args.scenario)
        folders = [_folder(args.out, job, len(jobs)) for job in jobs]
        for folder in folders:
            folder.mkdir(parents=True, exist_ok=True)
    except (ValueError, OSError) as err:
        print(f"python -m compare.run: error: {_one_line(err)}", file=sys.stderr)
        return 2
    return run(args, argv, s, list(zip(jobs, folders, strict=True)))


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


if __name__ == "__main__":
    sys.exit(main())
