"""Tables in the shape of the paper's Table III, from flat run rows (``records.flat_row``).

"solved" counts the plans whose verdict (``PlanResult.status``) is solved: converged, collision-free by
the exact geometry with the moving obstacles, and in the goal region.

Each cell is the median over seeds with the range ``[min, max]`` when the seeds differ. Runs that
raised or were interrupted carry NaN and drop out of the medians; the counts (collision-free,
converged) are over every seed, failed ones included, so nothing disappears silently.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

Row = dict[str, Any]


@dataclass(frozen=True)
class Column:
    """A table column: ``value(row) -> float`` (NaN when missing) summarised and printed with ``fmt``."""

    header: str
    value: Callable[[Row], float]
    fmt: str


@dataclass(frozen=True)
class CountColumn:
    """A column counting the runs where ``row[key]`` is true, printed as ``k/n``."""

    header: str
    key: str


def _key(name: str) -> Callable[[Row], float]:
    return lambda row: _as_float(row.get(name))


def _field_share(row: Row) -> float:
    """Field training time as a percentage of the method's total time."""
    total = _as_float(row.get("timings.total"))
    train = _as_float(row.get("timings.field_training"))
    return 100.0 * train / total if total > 0 else math.nan


def _as_float(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


PAPER_COLUMNS: tuple[Column, ...] = (
    Column("time s", _key("timings.total"), "{:.2f}"),
    Column("length m", _key("metrics.length"), "{:.1f}"),
    Column("cusps", _key("metrics.cusps"), "{:.0f}"),
    Column("max curv 1/m", _key("metrics.max_curvature"), "{:.3f}"),
    Column("norm curv", _key("metrics.normalized_curvature"), "{:.3g}"),
    Column("AOL", _key("metrics.aol"), "{:.3g}"),
)
CHECK_COLUMNS: tuple[Column | CountColumn, ...] = (
    CountColumn("solved", "solved"),
    CountColumn("collision-free", "collision_free"),
    CountColumn("converged", "converged"),
    Column("clearance to car m", _key("min_clearance_moving"), "{:.2f}"),
    Column("nonhol. res m", _key("residuals.nonholonomic"), "{:.1e}"),
    Column("vel. res m", _key("residuals.velocity"), "{:.1e}"),
    Column("cost", _key("cost"), "{:.4g}"),
    Column("iterations", _key("iterations"), "{:.0f}"),
    Column("field share %", _field_share, "{:.0f}"),
)


def summarise(values: Sequence[float]) -> tuple[float, float, float, int]:
    """(median, min, max, number of finite values) of ``values``, NaN ignored (all NaN -> NaNs, 0)."""
    arr = np.asarray([_as_float(v) for v in values], dtype=float)
    finite = arr[~np.isnan(arr)]
    if finite.size == 0:
        return math.nan, math.nan, math.nan, 0
    return float(np.median(finite)), float(finite.min()), float(finite.max()), int(finite.size)


def format_cell(values: Sequence[float], fmt: str) -> str:
    """``median [min, max]`` with ``fmt``; the bare value when all seeds agree; ``-`` when none exists."""
    med, lo, hi, n = summarise(values)
    if n == 0:
        return "-"
    text = fmt.format(med)
    if n > 1 and fmt.format(lo) != fmt.format(hi):
        text += f" [{fmt.format(lo)}, {fmt.format(hi)}]"
    return text


def format_count(rows: Sequence[Row], key: str) -> str:
    """``k/n``: rows whose ``key`` is true (1.0) out of all rows."""
    hits = sum(1 for r in rows if _as_float(r.get(key)) == 1.0)
    return f"{hits}/{len(rows)}"


def _cell(rows: Sequence[Row], column: Column | CountColumn) -> str:
    if isinstance(column, CountColumn):
        return format_count(rows, column.key)
    return format_cell([column.value(r) for r in rows], column.fmt)


def render(header: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    """A plain-text table: first column left-aligned, the others right-aligned."""
    widths = [max(len(str(line[i])) for line in [header, *body]) for i in range(len(header))]

    def line(cells: Sequence[str]) -> str:
        parts = [str(cells[0]).ljust(widths[0])]
        parts += [str(c).rjust(w) for c, w in zip(cells[1:], widths[1:], strict=True)]
        return "  ".join(parts).rstrip()

    rule = "-" * (sum(widths) + 2 * (len(widths) - 1))
    return "\n".join([line(header), rule, *(line(b) for b in body)])


def method_table(rows: Sequence[Row], columns: Sequence[Column | CountColumn],
                 methods: Sequence[str] | None = None) -> str:
    """One line per method (in ``methods`` order, default first-seen) summarising its seeds."""
    order = list(methods) if methods is not None else list(dict.fromkeys(r["method"] for r in rows))
    body = []
    for method in order:
        mine = [r for r in rows if r["method"] == method]
        if mine:
            body.append([method, *(_cell(mine, c) for c in columns)])
    return render(["method", *(c.header for c in columns)], body)


def failures(rows: Sequence[Row], status: str = "error") -> list[str]:
    """One line per run with ``status`` (default: those that raised): ``method seed k: message``."""
    return [f"{r['method']} seed {r['seed']}: {r.get('message', '')}" for r in rows if r["status"] == status]


def full_report(rows: Sequence[Row], title: str, footer: Sequence[str] = (),
                methods: Sequence[str] | None = None) -> str:
    """The printed report: title, the Table III columns, the verification columns, footer, failures."""
    seeds = sorted({int(r["seed"]) for r in rows})
    parts = [
        title,
        f"medians over {len(seeds)} seed(s) {seeds}, [min, max] where they differ",
        "",
        method_table(rows, PAPER_COLUMNS, methods),
        "",
        method_table(rows, CHECK_COLUMNS, methods),
    ]
    if any("commonroad.accepted" in r for r in rows):
        parts += ["", "CommonRoad's solution checker (valid_solution) on each run's solution file:",
                  method_table(rows, (CountColumn("accepted", "commonroad.accepted"),), methods)]
        parts += [f"  {r['method']} seed {r['seed']}: rejected: {r['commonroad.failed']}" for r in rows
                  if r.get("commonroad.failed")]
    if footer:
        parts += ["", *footer]
    failed = failures(rows)
    if failed:
        parts += ["", "runs that raised (recorded with status 'error'):", *("  " + f for f in failed)]
    stopped = failures(rows, "interrupted")
    if stopped:
        parts += ["", "runs stopped by Ctrl-C (status 'interrupted', not finished):",
                  *("  " + f for f in stopped)]
    return "\n".join(parts)
