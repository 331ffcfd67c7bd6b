"""``python -m compare.stiffness``: drive one plan at every control stiffness (the paper's Fig. 6).

    python -m compare.stiffness [--scenario crossing] [--plan results.json] [--method ipopt]
                                [--seed 0] [--out DIR]

The plan is a run's trajectory from a ``results.json`` written by ``compare.run`` (the first
collision-free run of ``--method`` / ``--seed`` when given, else the first run with a trajectory),
driven on that run's own scenario as recorded in the file (``random`` runs each have their own map);
``--scenario`` may only name that same scenario.
Without ``--plan`` the A* path of the scenario is re-timed with :func:`compare.sim.retime`
(start and stop at rest, comfortable accelerations): that plan is no planner's output and every
printout and figure says so. Prints a table per stiffness and writes ``stiffness.png`` and
``stiffness.json`` into ``--out``. Bad input: one line on stderr, exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from compare.drive import json_safe, plot_stiffness, stiffness_sweep
from compare.options import OneLineParser
from compare.records import check_writable, write_text

_COLUMNS = (
    ("stiffness", "stiffness", "{:.1f}"),
    ("max_following_error", "max err m", "{:.2f}"),
    ("mean_following_error", "mean err m", "{:.2f}"),
    ("max_accel", "max acc", "{:.2f}"),
    ("max_braking", "max brake", "{:.2f}"),
    ("max_abs_lateral", "max |lat|", "{:.2f}"),
    ("share_resultant_below_3p5", "res<3.5", "{:.3f}"),
    ("collision_free", "free", "{}"),
)


class UsageError(Exception):
    """Bad command-line input: reported as one line, exit code 2."""


def _parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="python -m compare.stiffness", description=__doc__.split("\n")[0])
    p.add_argument("--scenario", default=None,
                   help="scenario name or JSON path (default: the one in --plan, else crossing)")
    p.add_argument("--plan", type=Path, default=None, help="results.json from compare.run")
    p.add_argument("--method", default=None, help="which run of --plan to drive (method name)")
    p.add_argument("--seed", type=int, default=None, help="which run of --plan to drive (seed)")
    p.add_argument("--out", type=Path, default=Path("results/stiffness"), help="output folder")
    return p


def _load_results(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"--plan {path}: no such file") from None
    except (OSError, json.JSONDecodeError) as err:
        raise UsageError(f"--plan {path}: not a readable JSON file ({err})") from None
    if not isinstance(data, dict) or not isinstance(data.get("runs"), list):
        raise UsageError(f"--plan {path}: expected a compare.run results.json with a 'runs' list")
    return data


def _pick_run(runs: list, method: str | None, seed: int | None) -> dict:
    def wanted(r: dict) -> bool:
        return (isinstance(r, dict) and isinstance(r.get("trajectory"), dict)
                and (method is None or r.get("method") == method)
                and (seed is None or r.get("seed") == seed))

    candidates = [r for r in runs if wanted(r)]
    if not candidates:
        raise UsageError(f"no run with a trajectory matches method={method} seed={seed}")
    free = [r for r in candidates if r.get("collision_free")]
    return (free or candidates)[0]


def _scenario(name_or_path, fallback: dict | None):
    from dnfomp_nlp.scenario import Scenario, load_scenario

    try:
        if name_or_path is None and fallback is not None:
            return Scenario.from_dict(fallback)
        return load_scenario(name_or_path or "crossing")
    except (ValueError, TypeError, KeyError, OSError) as err:
        raise UsageError(f"--scenario: {err}") from None


def _recorded_scenario(data: dict, run: dict) -> dict | None:
    """The scenario dict that ``run`` was planned on: its entry in ``scenarios`` (compare.run writes
    every scenario there, one per seed for ``random``), else the single ``scenario``."""
    scenarios = data.get("scenarios")
    if isinstance(scenarios, dict) and isinstance(scenarios.get(run.get("scenario")), dict):
        return scenarios[run["scenario"]]
    single = data.get("scenario")
    if isinstance(single, dict) and run.get("scenario") in (None, single.get("name")):
        return single  # a run that does not name its scenario: the file's only one
    return None


def resolve_plan(args) -> tuple[object, object, str]:
    """(scenario, Trajectory, label) from the command-line arguments."""
    from compare.sim import retime
    from dnfomp_nlp.trajectory import Trajectory

    if args.plan is None:
        if args.method is not None or args.seed is not None:
            raise UsageError("--method/--seed select a run of --plan; give --plan too")
        from dnfomp_nlp.astar import astar_trajectory

        scenario = _scenario(args.scenario, None)
        try:
            path = astar_trajectory(scenario)
        except ValueError as err:
            raise UsageError(f"A* found no path in {scenario.name}: {err}") from None
        traj = retime(path, scenario.ego.desired_speed)
        return scenario, traj, f"{scenario.name}: A* path re-timed from rest (no planner's output)"
    data = _load_results(args.plan)
    run = _pick_run(data["runs"], args.method, args.seed)
    recorded = _recorded_scenario(data, run)
    if recorded is None and args.scenario is None:
        raise UsageError(f"--plan {args.plan}: the scenario {run.get('scenario')!r} of the chosen run is not "
                         "in the file; give it with --scenario")
    scenario = _scenario(args.scenario, recorded)
    if run.get("scenario") not in (None, scenario.name):
        raise UsageError(f"the chosen run was planned on {run.get('scenario')!r}, not on --scenario "
                         f"{scenario.name!r}: a plan is only driven on its own scenario")
    try:
        traj = Trajectory.from_dict(run["trajectory"])
    except ValueError as err:
        raise UsageError(f"--plan {args.plan}: bad trajectory: {err}") from None
    return scenario, traj, f"{scenario.name}: {run.get('method')} seed {run.get('seed')} plan"


def format_table(rows: dict[float, dict]) -> str:
    header = "  ".join(f"{title:>10}" for _, title, _ in _COLUMNS)
    lines = [header]
    for s in sorted(rows, reverse=True):
        lines.append("  ".join(f"{fmt.format(rows[s][key]):>10}" for key, _, fmt in _COLUMNS))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or the parser already printed its one-line error
        return int(exc.code or 0)
    try:  # every input (the plan, its scenario, the output folder) before the drives
        scenario, traj, label = resolve_plan(args)
        check_writable(args.out)
    except (UsageError, OSError) as err:
        print(f"python -m compare.stiffness: error: {err}", file=sys.stderr)
        return 2
    sweep = stiffness_sweep(scenario, traj)
    rows = {s: m for s, (_, m) in sweep.items()}
    print(f"Driving {label} (kinematic simulation, not BeamNG):")
    print(format_table(rows))
    out = args.out
    png = plot_stiffness(rows, out / "stiffness.png", title=f"Control stiffness: {label}")
    record = {"plan": label, "scenario": scenario.name,
              "rows": [json_safe(rows[s]) for s in sorted(rows, reverse=True)]}
    write_text(out / "stiffness.json", json.dumps(record, indent=1))
    print(f"wrote {png} and {out / 'stiffness.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
