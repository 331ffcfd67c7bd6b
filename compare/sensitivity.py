"""``python -m compare.sensitivity``: trajectory quality against w_time / w_vel (the paper's Fig. 5).

Example::

    python -m compare.sensitivity --scenario crossing                        # adam, ipopt; 5 ratios, 1 seed
    python -m compare.sensitivity --scenario crossing --seeds 2 --ratios 0.1,1,10 --out out/
    python -m compare.sensitivity --scenario crossing --quick                # smoke run, seconds

The velocity weight stays at Table I's w_vel (100) and the time-regularisation weight is set to
``ratio * w_vel``; every other weight keeps its Table I value. The A* start is computed once and
handed to every run (``initial=``). Per (method, ratio, seed) the run's record (``records.run_record``)
is kept with the ratio, the weights and the sensitivity measures of :func:`sensitivity_measures`.

Outputs in ``--out`` (default ``results/sensitivity/<scenario>/``): ``sensitivity.csv`` (one row per
run), ``sensitivity.json`` (scenario, settings, experiment, runs with trajectories), ``table.txt``
(printed too) and ``sensitivity.png``. Bad input: one stderr line, exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from compare import figures, records, tables  # noqa: E402
from compare.options import OneLineParser  # noqa: E402
from compare.peers import register_peers  # noqa: E402
from compare.run import parse_methods, parse_seeds  # noqa: E402
from dnfomp_nlp.astar import astar_trajectory  # noqa: E402
from dnfomp_nlp.config import resolves  # noqa: E402
from dnfomp_nlp.planning import make_config, plan, problem_from_scenario  # noqa: E402
from dnfomp_nlp.registry import METHODS  # noqa: E402
from dnfomp_nlp.scenario import Scenario, load_scenario  # noqa: E402
from dnfomp_nlp.scenarios import SCENARIOS  # noqa: E402
from dnfomp_nlp.trajectory import Trajectory  # noqa: E402
from formulations.problem import Weights, trajectory_cost  # noqa: E402

PROG = "python -m compare.sensitivity"
DEFAULT_METHODS = ("adam", "ipopt")
DEFAULT_RATIOS = (0.1, 0.3, 1.0, 3.0, 10.0)
QUICK_RATIOS = (0.1, 10.0)
DEFAULT_SEEDS = 1
N_POSES = 100
QUICK_N_POSES = 40
#: --quick: smaller budgets where the method's config has the field (ipopt is shortened by the poses)
QUICK_OPTIONS: dict[str, dict[str, Any]] = {"adam": {"iterations": 200}}
#: columns that lead sensitivity.csv, before the standard run columns of ``records.run_columns``
LEADING = ("scenario", "method", "ratio", "seed", "w_time", "w_vel", "status", "success", "converged",
           "collision_free", "dt_cv", "ds_cv", "wall_s")


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description="Trajectory quality against the ratio w_time / w_vel "
                                             "(paper Fig. 5), w_vel fixed at Table I's value.")
    p.add_argument("--scenario", default="crossing",
                   help=f"a built-in name ({', '.join(SCENARIOS)}) or a scenario .json / CommonRoad .xml "
                        "path (default crossing)")
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                   help="comma list of methods whose config has loss weights "
                        f"(default {','.join(DEFAULT_METHODS)})")
    p.add_argument("--ratios", default=None,
                   help="comma list of positive ratios w_time / w_vel (default "
                        f"{','.join(f'{r:g}' for r in DEFAULT_RATIOS)}; "
                        f"{','.join(f'{r:g}' for r in QUICK_RATIOS)} with --quick)")
    p.add_argument("--seeds", default=None,
                   help=f"a count (seeds 0..n-1) or a comma list (default {DEFAULT_SEEDS})")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default results/sensitivity/<scenario>/)")
    p.add_argument("--quick", action="store_true",
                   help=f"smoke run: 2 ratios, 1 seed, {QUICK_N_POSES} poses, adam iterations=200")
    return p


# ----------------------------------------------------------------------------- input
def parse_ratios(text: str) -> list[float]:
    """``"0.1,1,10"`` -> [0.1, 1.0, 10.0]; ValueError unless distinct, finite and positive."""
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"--ratios must be a comma list of positive numbers (e.g. 0.1,1,10), "
                         f"got {text!r}") from None
    if not values:
        raise ValueError("--ratios needs at least one ratio")
    bad = [v for v in values if not (math.isfinite(v) and v > 0)]
    if bad:
        raise ValueError(f"--ratios must be positive and finite (w_time = ratio * w_vel), got {bad[0]:g}")
    if len(set(values)) != len(values):
        raise ValueError(f"--ratios lists a ratio twice: {text!r}")
    return values


def check_weighted(method: str) -> None:
    """ValueError unless ``method`` optimises times with a velocity and a time term (a ``weights`` field
    in its config and not a static planner)."""
    config = METHODS[method].config_cls()
    if not hasattr(config, "weights"):
        raise ValueError(f"method {method!r} has no loss weights to vary")
    if getattr(getattr(config, "solver", None), "dynamic", True) is False:
        raise ValueError(f"method {method!r} is static: it has no velocity or time term, so the ratio "
                         "w_time / w_vel does not affect it")


@dataclass(frozen=True)
class Settings:
    """A validated sweep: methods x ratios x seeds on one scenario."""

    label: str
    scenario: Scenario
    methods: list[str]
    ratios: list[float]
    seeds: list[int]
    n_poses: int
    options: dict[str, dict[str, Any]]
    quick: bool
    w_vel: float


def resolve_settings(args: argparse.Namespace) -> Settings:
    """Settings from the parsed arguments; ValueError / OSError on bad input, before anything runs."""
    methods = parse_methods(args.methods)
    for m in methods:
        check_weighted(m)
    default_ratios = QUICK_RATIOS if args.quick else DEFAULT_RATIOS
    ratios = parse_ratios(args.ratios) if args.ratios is not None else list(default_ratios)
    default_seeds = 1 if args.quick else DEFAULT_SEEDS
    seeds = parse_seeds(args.seeds) if args.seeds is not None else list(range(default_seeds))
    options: dict[str, dict[str, Any]] = {}
    for m in methods:
        quick = QUICK_OPTIONS.get(m, {}) if args.quick else {}
        options[m] = {k: v for k, v in quick.items() if resolves(METHODS[m].config_cls(), k)}
        make_config(m, options[m])  # invalid options fail here
    scenario = load_scenario(args.scenario)
    label = args.scenario if args.scenario in SCENARIOS else Path(args.scenario).stem
    n_poses = QUICK_N_POSES if args.quick else N_POSES
    return Settings(label, scenario, methods, ratios, seeds, n_poses, options, args.quick, Weights().vel)


# ----------------------------------------------------------------------------- measures
def coefficient_of_variation(values: np.ndarray) -> float:
    """std / mean of ``values`` (dimensionless; 0 = perfectly even); NaN for an empty or zero-mean array."""
    v = np.asarray(values, dtype=float)
    if v.size == 0 or not np.mean(v) > 0:
        return math.nan
    return float(np.std(v) / np.mean(v))


def sensitivity_measures(traj: Trajectory) -> dict[str, float]:
    """The parametrisation measures of Fig. 5: dt_cv (CV of the time steps) and ds_cv (CV of the
    (x, y) segment lengths, i.e. spatial point clustering); both 0 for a uniform trajectory."""
    ds = np.hypot(np.diff(traj.x), np.diff(traj.y))
    return {"dt_cv": coefficient_of_variation(np.diff(traj.t)), "ds_cv": coefficient_of_variation(ds)}


def weights_for(ratio: float, w_vel: float) -> Weights:
    """Table I weights with w_vel kept and w_time = ratio * w_vel."""
    return dataclasses.replace(Weights(), time=ratio * w_vel, vel=w_vel)


# ----------------------------------------------------------------------------- the sweep
def one_run(s: Settings, initial: Trajectory, method: str, ratio: float, seed: int) -> dict[str, Any]:
    """The record of one (method, ratio, seed): ``records.run_record`` (or ``failed_record`` when the
    method raised) plus ratio, w_time, w_vel, success, dt_cv, ds_cv and wall_s (s)."""
    w = weights_for(ratio, s.w_vel)
    extra = {"ratio": float(ratio), "w_time": float(w.time), "w_vel": float(w.vel)}
    t0 = time.perf_counter()
    try:
        result = plan(s.scenario, method, seed=seed, n_poses=s.n_poses, initial=initial, weights=w,
                      **s.options[method])
    except Exception as err:  # noqa: BLE001 - a sweep records a failed run and goes on
        record = records.failed_record(s.scenario.name, method, seed, err)
        return {**record, **extra, "success": False, "dt_cv": None, "ds_cv": None,
                "wall_s": time.perf_counter() - t0}
    wall = time.perf_counter() - t0
    cost = trajectory_cost(result.trajectory.poses, problem_from_scenario(s.scenario, result.trajectory.n))
    record = records.run_record(result, s.scenario.name, cost=cost)
    return {**record, **extra, "success": bool(result.success), **sensitivity_measures(result.trajectory),
            "wall_s": wall}


def sweep(s: Settings, initial: Trajectory) -> list[dict[str, Any]]:
    """Every (method, ratio, seed), methods outermost; a progress bar on a terminal only."""
    from tqdm import tqdm

    out = []
    jobs = [(m, r, k) for m in s.methods for r in s.ratios for k in s.seeds]
    with tqdm(total=len(jobs), unit="run", file=sys.stderr, disable=not sys.stderr.isatty()) as bar:
        for method, ratio, seed in jobs:
            bar.set_description(f"{method} ratio {ratio:g} seed {seed}")
            out.append(one_run(s, initial, method, ratio, seed))
            bar.update()
    return out


def csv_row(record: dict[str, Any]) -> dict[str, Any]:
    """The flat row of a sweep record: ``records.flat_row`` plus the sensitivity columns."""
    row = records.flat_row(record)
    for key in ("ratio", "w_time", "w_vel", "success", "dt_cv", "ds_cv", "wall_s"):
        value = record.get(key)
        row[key] = math.nan if value is None else float(value)
    return row


def csv_columns(rows: Sequence[dict[str, Any]]) -> list[str]:
    standard = [c for c in records.run_columns(rows) if c not in LEADING]
    return records.columns(rows, [*LEADING, *standard])


# ----------------------------------------------------------------------------- table
TABLE_COLUMNS: tuple[tables.Column | tables.CountColumn, ...] = (
    tables.CountColumn("success", "success"),
    tables.CountColumn("collision-free", "collision_free"),
    tables.Column("length m", lambda r: r["metrics.length"], "{:.1f}"),
    tables.Column("max curv 1/m", lambda r: r["metrics.max_curvature"], "{:.3f}"),
    tables.Column("norm curv", lambda r: r["metrics.normalized_curvature"], "{:.3g}"),
    tables.Column("AOL", lambda r: r["metrics.aol"], "{:.3g}"),
    tables.Column("duration s", lambda r: r["metrics.duration"], "{:.1f}"),
    tables.Column("mean v m/s", lambda r: r["metrics.mean_speed"], "{:.2f}"),
    tables.Column("max|v-ve| m/s", lambda r: r["metrics.max_speed_error"], "{:.2f}"),
    tables.Column("dt CV", lambda r: r["dt_cv"], "{:.3f}"),
    tables.Column("ds CV", lambda r: r["ds_cv"], "{:.3f}"),
    tables.Column("clear. car m", lambda r: r["min_clearance_moving"], "{:.2f}"),
    tables.Column("wall s", lambda r: r["wall_s"], "{:.1f}"),
)


def _cell(rows: Sequence[dict[str, Any]], column: tables.Column | tables.CountColumn) -> str:
    if isinstance(column, tables.CountColumn):
        return tables.format_count(rows, column.key)
    return tables.format_cell([column.value(r) for r in rows], column.fmt)


def sweep_table(rows: Sequence[dict[str, Any]], methods: Sequence[str], ratios: Sequence[float]) -> str:
    """One line per (method, ratio): counts over seeds, medians [min, max] of the measures."""
    body = []
    for method in methods:
        for ratio in ratios:
            mine = [r for r in rows if r["method"] == method and r["ratio"] == ratio]
            if mine:
                body.append([method, f"{ratio:g}", *(_cell(mine, c) for c in TABLE_COLUMNS)])
    return tables.render(["method", "wt/wv", *(c.header for c in TABLE_COLUMNS)], body)


def report(rows: Sequence[dict[str, Any]], s: Settings, astar_s: float) -> str:
    lines = [
        f"Sensitivity to w_time / w_vel, scenario '{s.label}' "
        f"(w_vel = {s.w_vel:g} fixed, w_time = ratio * w_vel)",
        f"medians over {len(s.seeds)} seed(s) {s.seeds}, [min, max] where they differ; {s.n_poses} poses; "
        f"A* start shared ({astar_s:.2f} s, not in wall s)",
        "",
        sweep_table(rows, s.methods, s.ratios),
        "",
        "success: the solver converged and the exact geometry (moving car included) finds no collision;",
        "dt CV / ds CV: coefficient of variation of the time steps / of the (x, y) segment lengths "
        "(0 = even);",
        "max|v-ve|: largest segment speed error against the desired speed; clear. car: min distance to the "
        "moving car.",
    ]
    if s.quick:
        lines.append(f"--quick: options {({m: o for m, o in s.options.items() if o})}")
    failed = tables.failures(rows)
    if failed:
        lines += ["", "runs that raised (recorded with status 'error'):", *("  " + f for f in failed)]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- figure
#: (csv column, axis label) of each panel
PANELS: tuple[tuple[str, str], ...] = (
    ("metrics.length", "path length (m)"),
    ("metrics.normalized_curvature", "normalised curvature"),
    ("dt_cv", "time-step unevenness: CV of dt"),
    ("ds_cv", "spatial point clustering: CV of |dp|"),
    ("metrics.max_speed_error", "max |speed - desired| (m/s)"),
    ("min_clearance_moving", "min clearance to the moving car (m)"),
)


def plot_sensitivity(rows: Sequence[dict[str, Any]], path: Path, methods: Sequence[str], title: str,
                     notes: Sequence[str] = ()) -> Path:
    """One panel per measure against the ratio (log x): per method the median over seeds (line) and every
    run (filled marker = success, red-edged cross = failed: not converged or colliding). ``notes``:
    caption lines under the legend."""
    colors = figures.method_colors(methods)
    fig, axes = plt.subplots(2, 3, figsize=(14.0, 8.0), layout="constrained")
    for i, (ax, (key, label)) in enumerate(zip(axes.ravel(), PANELS, strict=True)):
        for k, method in enumerate(methods):
            mine = [r for r in rows if r["method"] == method]
            ratios = sorted({r["ratio"] for r in mine})
            # methods side by side in x so their markers do not hide each other (log axis: a factor)
            shift = 1.0 + 0.04 * (k - 0.5 * (len(methods) - 1))
            med = [tables.summarise([r[key] for r in mine if r["ratio"] == q])[0] for q in ratios]
            ax.plot(np.array(ratios) * shift, med, color=colors[method], lw=1.5, label=f"{method} (median)")
            for ok, style in ((True, {"marker": "o", "mfc": colors[method], "mec": colors[method], "ms": 6}),
                              (False, {"marker": "X", "mfc": "white", "mec": "red", "ms": 9, "mew": 1.5})):
                pts = [(r["ratio"] * shift, r[key]) for r in mine if (r["success"] == 1.0) == ok]
                if pts:
                    ax.plot(*zip(*pts, strict=True), ls="none", **style)
        ax.axvline(1.0, color="grey", ls=":", lw=1.0)
        ax.set_xscale("log")
        ax.ticklabel_format(axis="y", useOffset=False)
        if i >= len(PANELS) - axes.shape[1]:
            ax.set_xlabel("w_time / w_vel  (w_vel = 100 fixed)")
        ax.set_title(label, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
    handles = [plt.Line2D([], [], color=colors[m], lw=1.5, marker="o", label=f"{m}: median over seeds, "
                          "dots = successful runs") for m in methods]
    handles.append(plt.Line2D([], [], ls="none", marker="X", mfc="white", mec="red", ms=9, mew=1.5,
                              label="failed run (not converged or collides; drawn at its values)"))
    handles.append(plt.Line2D([], [], color="grey", ls=":", label="ratio 1 (Table I)"))
    handles += [plt.Line2D([], [], ls="none", label=f"note: {n}") for n in notes]
    fig.legend(handles=handles, loc="outside lower center", ncol=2, fontsize=9, frameon=False)
    fig.suptitle(title, fontsize=12)
    try:
        with records.atomic_path(path) as tmp:  # an interrupted save leaves no truncated image
            fig.savefig(tmp, dpi=120, bbox_inches="tight")
    finally:
        plt.close(fig)
    return Path(path)


def figure_notes(s: Settings) -> list[str]:
    """Caption lines: which methods re-sample their poses evenly (so their CVs are 0 by construction)."""
    even = [m for m in s.methods
            if getattr(make_config(m, s.options[m]).solver, "reparam_mode", None) == "arclength"]
    if not even:
        return []
    return [f"{', '.join(even)}: re-samples the trajectory at uniform times and uniform arc length every "
            "reparam_every iterations and at the end, so its CVs of dt and |dp| are 0 by construction"]


# ----------------------------------------------------------------------------- main
def write_outputs(folder: Path, s: Settings, recs: list[dict[str, Any]], experiment: dict[str, Any],
                  text: str) -> list[Path]:
    rows = [csv_row(r) for r in recs]
    doc = {"scenario": s.scenario.to_dict(), "settings": experiment["settings"], "experiment": experiment,
           "runs": recs}
    title = (f"Trajectory quality against w_time / w_vel (w_time varied, w_vel = {s.w_vel:g}), scenario "
             f"'{s.label}': {len(s.seeds)} seed(s) per point, {s.n_poses} poses, shared A* start")
    return [
        records.write_csv(folder / "sensitivity.csv", rows, csv_columns(rows)),
        records.write_json(folder / "sensitivity.json", doc),
        records.write_text(folder / "table.txt", text + "\n"),
        plot_sensitivity(rows, folder / "sensitivity.png", s.methods, title, figure_notes(s)),
    ]


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; the exit status (0 ok, 1 every run raised, 2 bad input)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(1)
    register_peers()
    args = build_parser().parse_args(argv)
    try:
        s = resolve_settings(args)
        folder = args.out if args.out is not None else Path("results") / "sensitivity" / s.label
        folder.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        initial = astar_trajectory(s.scenario, n_poses=s.n_poses)
        astar_s = time.perf_counter() - t0
    except (ValueError, OSError) as err:
        print(f"{PROG}: error: {' '.join(str(err).split()) or type(err).__name__}", file=sys.stderr)
        return 2
    recs = sweep(s, initial)
    experiment = records.experiment_record(
        seeds=s.seeds,
        configs={m: dataclasses.asdict(make_config(m, s.options[m])) for m in s.methods},
        settings={"scenario": args.scenario, "methods": s.methods, "ratios": s.ratios, "w_vel": s.w_vel,
                  "n_poses": s.n_poses, "options": s.options, "quick": s.quick, "astar_seconds": astar_s},
        argv=argv,
    )
    experiment["command"] = " ".join([Path(sys.executable).name, "-m", "compare.sensitivity", *argv])
    text = report([csv_row(r) for r in recs], s, astar_s)
    print(text)
    written = write_outputs(folder, s, recs, experiment, text)
    print(f"\nwrote {', '.join(p.name for p in written)} to {folder}/")
    if all(r["status"] == records.ERROR_STATUS for r in recs):
        print(f"{PROG}: error: every run raised (see the messages above)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
