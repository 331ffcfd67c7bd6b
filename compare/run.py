"""``python -m compare.run``: every method on the same scenarios and seeds, then records, a table, figures.

Example::

    python -m compare.run --scenario crossing                  # default methods, 5 seeds
    python -m compare.run --scenario crossing --quick          # smoke run, well under a minute
    python -m compare.run --scenario my_map.json --methods ipopt,adam --seeds 0,3,7 --out out/
    python -m compare.run --scenario maps/ --jobs 4            # every .json / .xml in maps/, 4 processes
    python -m compare.run --scenario all --dask tcp://HOST:8786   # on a running Dask cluster
    python -m compare.run --scenario all --resume              # after Ctrl-C: only the runs not recorded

Per scenario the initial path is computed once (before any run, so a scenario without one fails at
once) and handed to every method (``initial=``); every method trains its own collision field from
that start with its own seed. ``random`` plans each seed on its own ``random_city(seed)``.

Every input is checked before anything is computed (options, sizes, scenarios, initial paths, the
output folder, the Dask scheduler): bad input is reported on one stderr line with exit status 2.

Outputs in ``--out`` (default ``results/<scenario>/``; one sub-folder per scenario for ``all`` or a
folder of scenarios): ``runs.jsonl`` (each run appended as it ends), then ``results.json``,
``runs.csv``, ``trace.csv``, ``experiment.json``, ``table.txt`` and the figures, each written
atomically (see ``compare.records``). The outputs of an earlier run in the folder are removed when
a new run starts (kept with ``--resume``, which reuses the runs of ``runs.jsonl`` that have the same
scenario, method, seed and settings).

Ctrl-C stops the run in progress within about a second (also inside an IPOPT solve), records it as
``interrupted``, writes the records of the finished runs (``results.json`` says ``complete: false``)
and exits with status 130. Exit status 1: every run raised.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from compare import records, sweep, tables
from compare.options import OneLineParser, find_paths, split_settings, typed_options
from compare.peers import OPTIONAL_METHODS, register_peers
from dnfomp_nlp.registry import METHODS

PROG = "python -m compare.run"
DEFAULT_METHODS = ("ipopt", "sqp_osqp", "adam", "nfomp")
SPECIAL_SCENARIOS = ("random", "all", "traffic")
SCENARIO_SUFFIXES = (".json", ".xml")
DEFAULT_SEEDS = 5
DEFAULT_N_POSES = 100
QUICK_N_POSES = 40
MAX_JOBS = 256
#: --quick: smaller iteration budgets, applied to every option of that name in the method's config
#: tree (the applied options are printed and recorded in experiment.json)
QUICK_OPTIONS: dict[str, dict[str, Any]] = {
    "ipopt": {"max_iter": 150},
    "sqp_osqp": {"max_iter": 60},
    "adam": {"iterations": 400},
    "nfomp": {"iterations": 400},
    "ompl": {"time_limit": 2.0},
}
#: wall-clock budgets (s) that end a run (or a round of it) early when the machine is loaded;
#: --no-time-limits sets each to UNLIMITED_S so that a run's result does not depend on the load
WALL_CLOCK_OPTIONS = ("time_budget_s", "max_wall_time", "max_seconds")
UNLIMITED_S = 1e6
#: the files an earlier run left in a folder (removed when a new run starts there)
OUTPUT_FILES = ("results.json", "runs.csv", "trace.csv", "experiment.json", "table.txt", "paths.png",
                "speeds.png", "convergence.png", "field_slice.png", "animation.gif", "acceleration.png")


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


def build_parser() -> argparse.ArgumentParser:
    from dnfomp_nlp.planning import MAX_POSES, MIN_POSES
    from dnfomp_nlp.scenario import builtin_scenarios

    scenario_names = [*builtin_scenarios(), *SPECIAL_SCENARIOS]
    available = [m for m in DEFAULT_METHODS if m in METHODS]
    p = OneLineParser(
        prog=PROG,
        description="Run planning methods side by side on scenarios and seeds; write records, "
                    "a Table III-like summary and figures.",
    )
    p.add_argument("--scenario", required=True,
                   help=f"{', '.join(scenario_names)} ('random' = random_city(seed) per seed, 'all' = "
                        "the three city maps, 'traffic' = every traffic case), a scenario .json / "
                        "CommonRoad .xml path, or a folder (every "
                        ".json and .xml in it)")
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
                   help=f"poses per trajectory, {MIN_POSES}..{MAX_POSES} (default "
                        f"{DEFAULT_N_POSES}; {QUICK_N_POSES} with --quick)")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="METHOD.PATH=VALUE",
                   help="a method config option, e.g. --set ipopt.max_iter=100 (repeatable); the value "
                        "is read by the option's type")
    p.add_argument("--no-time-limits", dest="time_limits", action="store_false",
                   help=f"lift the wall-clock budgets ({', '.join(WALL_CLOCK_OPTIONS)}) to "
                        f"{UNLIMITED_S:g} s, so that results do not depend on how loaded the machine is")
    p.add_argument("--jobs", type=int, default=1,
                   help=f"worker processes running (scenario, method, seed) runs at once (1..{MAX_JOBS}, "
                        "default 1: in this process)")
    p.add_argument("--dask", metavar="ADDRESS", default=None,
                   help="run on an existing Dask cluster, e.g. tcp://HOST:8786 (pip install '.[cluster]')")
    p.add_argument("--resume", action="store_true",
                   help="keep the runs already in <out>/runs.jsonl with the same scenario, method, seed "
                        "and settings, and run only the others")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads per process (default 1, or DNFOMP_TORCH_THREADS)")
    return p


# ----------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class Group:
    """One output folder: a label and the scenario each seed is planned on."""

    label: str
    scenario_for: Callable[[int], Any]
    shared: bool  # True when every seed uses the same scenario


@dataclass
class Settings:
    methods: list[str]
    seeds: list[int]
    n_poses: int
    options: dict[str, dict[str, Any]]  # method -> typed options (dotted path -> value)
    quick: bool = False
    animate: bool = False
    drive: bool = False
    time_limits: bool = True
    jobs: int = 1
    dask: str | None = None
    resume: bool = False
    threads: int = 1


def _bounded_int(name: str, value: int, lo: int, hi: int) -> int:
    if not lo <= value <= hi:
        raise ValueError(f"{name} must be between {lo} and {hi}, got {value}")
    return value


def resolve_settings(args: argparse.Namespace) -> Settings:
    """Validated settings from the parsed arguments; ValueError / TypeError naming the bad input."""
    from dnfomp_nlp.planning import MAX_POSES, MIN_POSES, make_config  # plan()'s own bounds on the poses
    from field.threads import default_torch_threads

    methods = parse_methods(args.methods)
    if args.seeds is not None:
        seeds = parse_seeds(args.seeds)
    else:
        seeds = list(range(1 if args.quick else DEFAULT_SEEDS))
    n_poses = args.n_poses
    if n_poses is None:
        n_poses = QUICK_N_POSES if args.quick else DEFAULT_N_POSES
    _bounded_int("--n-poses", n_poses, MIN_POSES, MAX_POSES)
    jobs = _bounded_int("--jobs", args.jobs, 1, MAX_JOBS)
    if args.dask is not None and jobs != 1:
        raise ValueError("--jobs and --dask exclude each other (the cluster's workers set the parallelism)")
    threads = default_torch_threads() if args.threads is None else _bounded_int("--threads", args.threads, 1,
                                                                                 os.cpu_count() or 1024)
    texts = split_settings(args.settings, methods)
    options = {m: typed_options(m, texts[m], make_config) for m in methods}
    for m in methods:
        default = make_config(m, {})
        preset: dict[str, Any] = {}
        if args.quick:
            for name, value in QUICK_OPTIONS.get(m, {}).items():
                preset.update({path: value for path in find_paths(default, {name})})
        if not args.time_limits:
            preset.update({path: UNLIMITED_S for path in find_paths(default, WALL_CLOCK_OPTIONS)})
        explicit = {path.rsplit(".", 1)[-1] for path in options[m]}  # what the user set wins
        preset = {k: v for k, v in preset.items() if k.rsplit(".", 1)[-1] not in explicit}
        options[m] = {**preset, **options[m]}
        make_config(m, options[m])  # the merged set must hold too
    return Settings(methods, seeds, n_poses, options, quick=args.quick, animate=args.animate,
                    drive=args.drive, time_limits=args.time_limits, jobs=jobs, dask=args.dask,
                    resume=args.resume, threads=threads)


def groups_for(arg: str) -> list[Group]:
    """The output groups of ``--scenario``; ValueError / OSError for a bad name, file or folder."""
    from dnfomp_nlp.scenario import builtin_scenarios, load_scenario
    from dnfomp_nlp.scenarios import SCENARIOS, random_city
    from dnfomp_nlp.traffic import TRAFFIC_CASES

    if arg == "all":
        return [_fixed(name, SCENARIOS[name]()) for name in SCENARIOS]
    if arg == "traffic":
        return [_fixed(name, TRAFFIC_CASES[name]()) for name in TRAFFIC_CASES]
    if arg == "random":
        return [Group("random", random_city, shared=False)]
    builtin = builtin_scenarios()
    path = Path(arg)
    if arg not in builtin and path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in SCENARIO_SUFFIXES)
        if not files:
            raise ValueError(f"--scenario {arg}: the folder holds no .json or .xml scenario")
        groups, seen = [], set()
        for file in files:
            label = file.stem if file.stem not in seen else f"{file.stem}_{file.suffix[1:].lower()}"
            seen.add(label)
            groups.append(_fixed(label, _load(load_scenario, file)))
        return groups
    label = arg if arg in builtin else path.stem
    return [_fixed(label, _load(load_scenario, arg))]


def _load(load_scenario, where) -> Any:
    try:
        return load_scenario(where)
    except (ValueError, TypeError, KeyError) as err:
        text = str(err)
        raise ValueError(text if str(where) in text else f"scenario {where}: {text}") from None


def _fixed(label: str, scenario: Any) -> Group:
    return Group(label, lambda _seed: scenario, shared=True)


def _folder(out: Path | None, group: Group, n_groups: int) -> Path:
    if out is None:
        return Path("results") / group.label
    return out / group.label if n_groups > 1 else out


# ----------------------------------------------------------------------------- the sweep
@dataclass
class Plan:
    """What a sweep will run: the specs, and per group its scenarios, initial paths and their times."""

    specs: list[sweep.RunSpec]
    scenarios: dict[str, dict[str, Any]]  # group label -> scenario name -> Scenario
    initials: dict[str, dict[str, Any]]  # group label -> scenario name -> Trajectory
    astar_seconds: dict[str, dict[str, float]]
    failed: dict[str, list[dict[str, Any]]]  # group label -> records of seeds that could not start


def settings_key(scenario, method: str, seed: int, n_poses: int, config: Any) -> str:
    """What ``--resume`` matches: a hash of the scenario's content, method, seed, poses and config."""
    text = json.dumps(records.jsonable({"scenario": scenario.to_dict(), "method": method, "seed": seed,
                                        "n_poses": n_poses, "config": dataclasses.asdict(config)}),
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def plan_sweep(groups: Sequence[Group], s: Settings, folders: Sequence[Path] | None = None) -> Plan:
    """The runs of every group, with the initial paths (``dnfomp_nlp.planning.initial_path``) computed now.

    A fixed scenario without an initial path raises ValueError (bad input, before any run); a
    ``random`` seed whose map fails becomes an ``error`` record, one without a path a ``no_path``
    record, for every method. folders: each group's output folder; a CommonRoad scenario's runs write
    their solution files to its ``solutions/`` (and are judged by CommonRoad's checker).
    """
    from dnfomp_nlp.planning import NoPathError, initial_path, make_config

    configs = {m: make_config(m, s.options[m]) for m in s.methods}
    sweep_id = uuid.uuid4().hex
    out = Plan([], {}, {}, {}, {})
    folder_of = dict(zip((g.label for g in groups), folders, strict=True)) if folders is not None else {}
    for group in groups:
        scen, inits, times, failed = {}, {}, {}, []
        out.scenarios[group.label], out.initials[group.label] = scen, inits
        out.astar_seconds[group.label], out.failed[group.label] = times, failed
        for seed in s.seeds:
            try:
                scenario = group.scenario_for(seed)
                if scenario.name not in inits:
                    t0 = time.perf_counter()
                    inits[scenario.name] = initial_path(scenario, s.n_poses)
                    times[scenario.name] = time.perf_counter() - t0
                    scen[scenario.name] = scenario
            except (ValueError, MemoryError) as err:
                if group.shared:
                    raise ValueError(f"scenario {group.label!r}: no initial path: {_one_line(err)}") from None
                status = "no_path" if isinstance(err, NoPathError) else records.ERROR_STATUS
                failed += [records.failed_record(group.label, m, seed, err, status=status) for m in s.methods]
                continue
            source = scenario.source or ""
            solutions = None
            if group.label in folder_of and source.split("#")[0].lower().endswith(".xml"):
                solutions = str(folder_of[group.label] / "solutions")
            for method in s.methods:
                out.specs.append(sweep.RunSpec(
                    index=len(out.specs), label=group.label, scenario=scenario, method=method, seed=seed,
                    n_poses=s.n_poses, options=s.options[method], initial=inits[scenario.name],
                    key=settings_key(scenario, method, seed, s.n_poses, configs[method]),
                    keep_field=seed == s.seeds[0], sweep_id=sweep_id, solutions_dir=solutions))
    return out


def prepare_folder(folder: Path, resume: bool) -> dict[str, dict[str, Any]]:
    """Remove an earlier run's outputs (so that none looks current while this run goes on); with
    ``resume`` keep ``runs.jsonl`` and return its finished entries by run key."""
    stale = [folder / name for name in OUTPUT_FILES if (folder / name).exists()]
    for path in stale:
        path.unlink()
    solutions = sorted((folder / "solutions").glob("solution*.xml")) if not resume else []
    for path in solutions:  # an earlier run's CommonRoad solution files
        path.unlink()
    stale += solutions
    journal = folder / records.JOURNAL
    if not resume:
        if journal.exists():
            stale.append(journal)
            journal.unlink()
        entries = {}
    else:
        entries = {e["run_key"]: e for e in records.read_journal(journal)
                   if e.get("run_key") and e.get("status") != records.INTERRUPTED_STATUS}
    if stale:
        print(f"{folder}/: removed the outputs of an earlier run ({', '.join(p.name for p in stale)})")
    return entries


def _progress(total: int):
    """A tqdm bar on a terminal, else a no-op with the same interface."""
    if sys.stderr.isatty():
        from tqdm import tqdm

        return tqdm(total=total, unit="run", file=sys.stderr)
    return _NoBar()


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def execute_sweep(specs: Sequence[sweep.RunSpec], s: Settings, journals: dict[str, records.Journal],
                  client=None) -> tuple[dict[int, sweep.Outcome], bool]:
    """Run ``specs`` (serially, on ``s.jobs`` processes or on the Dask ``client``), journaling each
    outcome as it arrives; returns (outcomes by spec index, interrupted)."""
    outcomes: dict[int, sweep.Outcome] = {}
    by_index = {spec.index: spec for spec in specs}
    bar = _progress(len(specs))

    def sink(outcome: sweep.Outcome) -> None:
        outcomes[outcome.index] = outcome
        journals[by_index[outcome.index].label].append({**outcome.record, "trace": outcome.trace})
        bar.update()

    try:
        if client is not None:
            interrupted = sweep.run_dask(specs, sink, client)
        elif s.jobs > 1:
            interrupted = sweep.run_processes(specs, sink, s.jobs, s.threads)
        else:
            interrupted = sweep.run_serial(specs, sink)
    except KeyboardInterrupt:  # between runs (e.g. while a record was being written)
        interrupted = True
    finally:
        bar.close()
    return outcomes, interrupted


def add_drives(recs: Sequence[dict[str, Any]], scenarios: dict[str, Any], folder: Path) -> Path | None:
    """Drive every run's plan in the kinematic simulation, each on its own scenario; drive metrics go
    into the records; returns the acceleration figure."""
    from compare import drive as drive_mod
    from dnfomp_nlp.trajectory import Trajectory

    drives: dict[str, list] = {}
    for record in recs:
        if not record.get("trajectory"):
            continue
        traj = Trajectory.from_dict(record["trajectory"])
        d, metrics = drive_mod.drive_run(scenarios[record["scenario"]], traj)
        record["drive"] = metrics
        drives.setdefault(record["method"], []).append(d)
    if not drives:
        return None
    return drive_mod.plot_acceleration_distribution(drives, folder / "acceleration.png")


def make_figures(group: Group, recs: list[dict[str, Any]], traces: list[dict[str, Any]], fields: dict,
                 s: Settings, folder: Path, scenarios: dict[str, Any],
                 initials: dict[str, Any]) -> list[Path]:
    """The figures of one group (drawn on the first seed's scenario for 'random')."""
    from compare import figures

    if not scenarios:
        return []
    name = next(iter(scenarios))
    scenario = scenarios[name]
    mine = [r for r in recs if r["scenario"] == name]
    paths = [figures.plot_paths(scenario, mine, folder / "paths.png", initial=initials.get(name)),
             figures.plot_speeds(scenario, mine, folder / "speeds.png")]
    if traces:
        paths.append(figures.plot_convergence(traces, folder / "convergence.png", s.methods))
    for method in s.methods:
        blob = fields.get(method)
        record = next((r for r in mine if r["method"] == method and r["seed"] == s.seeds[0]), None)
        if blob is not None and record is not None:
            paths.append(figures.plot_field_slice(scenario, record, sweep.field_from_bytes(blob),
                                                  folder / "field_slice.png"))
            break
    if s.animate:
        frames = 40 if s.quick else 80
        paths.append(figures.animate(scenario, mine, folder / "animation.gif", max_frames=frames))
    return paths


def footer(group: Group, s: Settings, astar_seconds: dict[str, float]) -> list[str]:
    astar = ", ".join(f"{v:.2f} s" for v in astar_seconds.values())
    lines = [
        "time: the method's own time (field training + build + solve + verification), without the shared "
        f"initial path ({astar});",
        "every method starts from the same heading-aware initial path; each field-based method trains its "
        "own collision field from it with its own seed; "
        "collision-free is the exact geometry on the densified trajectory, moving car included;",
        "clearance to car: smallest ego-to-moving-car distance over the trajectory (m); "
        "residuals: max over poses; cost: trajectory_cost of the final trajectory (same for every method).",
    ]
    lines += [f"{m}: {METHODS[m].description}" for m in s.methods]
    if not group.shared:
        lines.append("random: each seed plans on its own random_city(seed) map.")
    if s.jobs > 1 or s.dask:
        where = f"Dask cluster {s.dask}" if s.dask else f"{s.jobs} worker processes"
        lines.append(f"runs shared the machine ({where}; jobs_on_host in the records): times are "
                     "under that load" + ("" if not s.time_limits else ", and so are the wall-clock budgets"))
    if s.quick:
        applied = {m: o for m, o in s.options.items() if o}
        lines.append(f"--quick: {s.n_poses} poses, options {applied}")
    return lines


def _resumed(entry: dict[str, Any], index: int) -> sweep.Outcome:
    record = {k: v for k, v in entry.items() if k != "trace"}
    return sweep.Outcome(index, record, list(entry.get("trace") or []))


def run(args: argparse.Namespace, argv: Sequence[str], s: Settings, groups: Sequence[Group],
        folders: Sequence[Path], sweep_plan: Plan, client=None) -> int:
    """Run the sweep, then write records, table and figures into each group's folder; the exit status."""
    from dnfomp_nlp.planning import make_config
    from field.threads import set_torch_threads

    set_torch_threads(s.threads)
    folder_of = {g.label: f for g, f in zip(groups, folders, strict=True)}
    journals = {label: records.Journal(folder / records.JOURNAL) for label, folder in folder_of.items()}
    done: dict[int, sweep.Outcome] = {}
    todo = []
    for label, folder in folder_of.items():
        kept = prepare_folder(folder, s.resume)
        for spec in (sp for sp in sweep_plan.specs if sp.label == label):
            if spec.key in kept:
                done[spec.index] = _resumed(kept[spec.key], spec.index)
            else:
                todo.append(spec)
    if s.resume:
        print(f"--resume: {len(done)} of {len(sweep_plan.specs)} runs already recorded, {len(todo)} to run")
    if (s.jobs > 1 or s.dask) and s.time_limits:
        print("note: under the load of parallel runs a wall-clock budget can end a run earlier than it "
              "would alone; --no-time-limits makes the results independent of the load", file=sys.stderr)
    outcomes, interrupted = execute_sweep(todo, s, journals, client)
    outcomes.update(done)

    any_ok = False
    for group in groups:
        folder = folder_of[group.label]
        specs = [sp for sp in sweep_plan.specs if sp.label == group.label]
        mine = [outcomes[sp.index] for sp in specs if sp.index in outcomes]
        recs = sweep_plan.failed[group.label] + [o.record for o in mine]
        planned = len(specs) + len(sweep_plan.failed[group.label])
        complete = not interrupted and len(recs) == planned
        traces = [row for o in mine for row in records.trace_rows(o.record, o.trace)]
        scenarios = sweep_plan.scenarios[group.label]
        drive_png = add_drives(recs, scenarios, folder) if s.drive and complete else None
        experiment = records.experiment_record(
            seeds=s.seeds,
            configs={m: dataclasses.asdict(make_config(m, s.options[m])) for m in s.methods},
            settings={"scenario": args.scenario, "job": group.label, "methods": s.methods,
                      "n_poses": s.n_poses, "options": s.options, "quick": s.quick,
                      "time_limits": s.time_limits,
                      "astar_seconds": sweep_plan.astar_seconds[group.label],
                      "sweep": {"jobs": s.jobs, "dask": s.dask, "threads": s.threads, "resumed": s.resume},
                      "method_descriptions": {m: METHODS[m].description for m in s.methods}},
            argv=argv,
        )
        written = records.write_all(folder, {k: v.to_dict() for k, v in scenarios.items()}, recs, traces,
                                    experiment, planned=planned, complete=complete)
        rows = [records.flat_row(r) for r in recs]
        title = f"Scenario '{group.label}'"
        if not complete:
            title += f" -- INTERRUPTED: {sum(r['finished'] for r in recs)} of {planned} runs finished"
        notes = footer(group, s, sweep_plan.astar_seconds[group.label])
        text = tables.full_report(rows, title, notes, s.methods)
        table = records.write_text(folder / "table.txt", text + "\n")
        print(text)
        pngs = []
        if complete:
            fields = {}
            for o in mine:
                if o.field_blob is not None and o.record["seed"] == s.seeds[0]:
                    fields.setdefault(o.record["method"], o.field_blob)
            pngs = make_figures(group, recs, traces, fields, s, folder, scenarios,
                                sweep_plan.initials[group.label])
            if drive_png is not None:
                pngs.append(drive_png)
        print(f"\nwrote {', '.join(p.name for p in [*written.values(), table, *pngs])} to {folder}/")
        any_ok = any_ok or any(r["status"] not in (records.ERROR_STATUS, records.INTERRUPTED_STATUS)
                               for r in recs)
    if interrupted:
        print(f"{PROG}: interrupted; the finished runs are recorded (--resume runs the others)",
              file=sys.stderr)
        return 130
    if not any_ok:
        print("error: every run raised (see the messages above)", file=sys.stderr)
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the exit status (0 ok, 1 every run raised, 2 bad input, 130 Ctrl-C)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    register_peers()
    args = build_parser().parse_args(argv)
    client = None
    try:  # bad input is the user's to fix: one line, exit status 2, before anything is computed
        s = resolve_settings(args)
        groups = groups_for(args.scenario)
        folders = [_folder(args.out, group, len(groups)) for group in groups]
        for folder in folders:
            records.check_writable(folder)
        if s.dask:
            client = sweep.connect(s.dask)
        sweep_plan = plan_sweep(groups, s, folders)  # initial paths: a scenario without one is bad input
    except (ValueError, TypeError, OSError, MemoryError) as err:
        print(f"{PROG}: error: {_one_line(err)}", file=sys.stderr)
        _close(client)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted before any run", file=sys.stderr)
        _close(client)
        return 130
    try:
        return run(args, argv, s, groups, folders, sweep_plan, client)
    except KeyboardInterrupt:  # while writing the final files (each is written whole or not at all)
        print(f"{PROG}: interrupted while writing the outputs; runs.jsonl holds every finished run",
              file=sys.stderr)
        return 130
    finally:
        _close(client)


def _close(client) -> None:
    if client is not None:
        client.close()


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


if __name__ == "__main__":
    sys.exit(main())
