"""Run records: what one (method, seed) run leaves behind, and the files they are written to.

Every run is one record whatever happened (OMPL Benchmark style): a run that raised is a record with
status ``"error"`` and its message, never a missing row; a run stopped by Ctrl-C is a record with
status ``"interrupted"`` and ``finished: false``. Analysis (tables, figures) reads records only.

Files in an output folder:

- ``runs.jsonl``: the journal, one JSON line per run appended (flushed and synced) as the run ends,
  with ``run_key`` (what ``--resume`` matches) and ``trace`` (the raw per-iteration rows) besides the
  record's keys. :func:`read_journal` skips a torn last line.
- written at the end by :func:`write_all`, each atomically (a temporary file in the same folder, then
  ``os.replace``), so a reader sees the old file or the new one, never a partial one:
  ``results.json``: ``{"complete": bool, "planned": int, "scenario": <Scenario.to_dict() or None>,
  "scenarios": {name: dict}, "runs": [record, ...]}``; ``complete`` is false when the sweep was
  interrupted (``runs`` then holds fewer than ``planned`` finished runs); ``scenario`` is set when
  every run used the same scenario (not for ``random``, where each seed has its own map).
  ``runs.csv``: one flat row per run (:func:`flat_row`), NaN where a value is missing.
  ``trace.csv``: per-iteration progress (:func:`trace_rows`).
  ``experiment.json``: versions, git revision, host, seeds, configs, command line, date.

In JSON, non-finite numbers (NaN, inf) are written as ``null`` so that strict parsers read the file.
"""

from __future__ import annotations

import csv
import datetime
import importlib.metadata
import json
import math
import os
import platform
import secrets
import subprocess
import sys
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

ERROR_STATUS = "error"
INTERRUPTED_STATUS = "interrupted"

METRIC_KEYS = (
    "length", "cusps", "max_curvature", "normalized_curvature", "aol", "duration", "mean_speed",
    "max_speed_error",
)
RESIDUAL_KEYS = ("nonholonomic", "velocity", "speed_excess", "curvature", "backward", "min_dt")
TIMING_KEYS = ("astar", "field_training", "build", "solve", "verification", "total")
SCALAR_KEYS = (
    "scenario", "method", "seed", "status", "finished", "converged", "collision_free",
    "min_clearance_static", "min_clearance_moving", "iterations", "objective", "cost", "rounds",
    "jobs_on_host",
)
TRACE_KEYS = ("scenario", "method", "seed", "iter", "wall_s", "objective", "violation")
NESTED = ("metrics", "residuals", "timings", "drive")
PACKAGES = ("numpy", "torch", "casadi", "osqp", "scipy", "shapely", "matplotlib", "tqdm", "ompl")


# ----------------------------------------------------------------------------- records
def run_record(result: Any, scenario_name: str | None = None, cost: float | None = None) -> dict[str, Any]:
    """The JSON record of one ``dnfomp_nlp.planning.PlanResult``.

    Keys: scenario, method, seed, status (the plan's verdict, ``dnfomp_nlp.planning.PLAN_STATUSES``),
    solver_status (the solver's own), goal_misses, finished (True), converged, collision_free,
    first_collision, min_clearance_static, min_clearance_moving (m), metrics, residuals, timings (s),
    iterations, objective (the method's own), cost (``formulations.problem.trajectory_cost`` of the final
    trajectory, the same for every method; None when not given), rounds, message, trajectory
    ({"x", "y", "theta", "t"} lists, m / rad / s).
    """
    report = result.collision
    return {
        "scenario": scenario_name or result.scenario,
        "method": result.method,
        "seed": int(result.seed),
        "status": str(result.status),
        "solver_status": str(result.solver_status),
        "goal_misses": list(result.goal_misses),
        "finished": True,
        "converged": bool(result.converged),
        "collision_free": bool(report.collision_free),
        "first_collision": report.first_collision,
        "min_clearance_static": float(report.min_clearance_static),
        "min_clearance_moving": float(report.min_clearance_moving),
        "metrics": {k: float(v) for k, v in result.metrics.items()},
        "residuals": {k: float(v) for k, v in result.residuals.items()},
        "timings": {k: float(v) for k, v in result.timings.items()},
        "iterations": int(result.iterations),
        "objective": float(result.objective),
        "cost": None if cost is None else float(cost),
        "rounds": int(result.rounds),
        "message": str(result.message),
        "trajectory": result.trajectory.to_dict(),
    }


def failed_record(scenario_name: str, method: str, seed: int, error: BaseException | str,
                  status: str = ERROR_STATUS) -> dict[str, Any]:
    """The record of a run that raised: status ``"error"``, the message, no numbers, no trajectory.

    With ``status=INTERRUPTED_STATUS``: a run stopped by Ctrl-C, ``finished`` False.
    """
    message = error if isinstance(error, str) else f"{type(error).__name__}: {error}"
    return {
        "scenario": scenario_name,
        "method": method,
        "seed": int(seed),
        "status": status,
        "finished": status != INTERRUPTED_STATUS,
        "converged": False,
        "collision_free": None,
        "first_collision": None,
        "min_clearance_static": None,
        "min_clearance_moving": None,
        "metrics": {},
        "residuals": {},
        "timings": {},
        "iterations": None,
        "objective": None,
        "cost": None,
        "rounds": None,
        "message": message,
        "trajectory": None,
    }


def _number(value: Any) -> float:
    """A CSV cell: numbers and booleans as float, None as NaN."""
    return math.nan if value is None else float(value)


def flat_row(record: dict[str, Any]) -> dict[str, Any]:
    """One flat CSV row of a record.

    Scalars keep their names; nested dicts become ``metrics.<key>``, ``residuals.<key>``,
    ``timings.<key>`` (and ``drive.<key>`` when a drive was simulated). Every standard column is
    present; a value a run did not produce (a failed run) is NaN. collision_free and converged
    are 1.0 / 0.0 (NaN when unknown).
    """
    row: dict[str, Any] = {
        "scenario": record["scenario"],
        "method": record["method"],
        "seed": int(record["seed"]),
        "status": record["status"],
    }
    for key in SCALAR_KEYS[4:]:
        row[key] = _number(record.get(key))
    row["solved"] = 1.0 if record["status"] == "solved" else 0.0
    row["solver_status"] = record.get("solver_status", "")
    verdict = record.get("commonroad")
    if verdict is not None:  # CommonRoad's own checker on the run's solution file
        row["commonroad.accepted"] = _number(verdict.get("accepted"))
        row["commonroad.failed"] = ",".join(verdict.get("failed") or [])
    for group, keys in (("metrics", METRIC_KEYS), ("residuals", RESIDUAL_KEYS), ("timings", TIMING_KEYS)):
        values = record.get(group) or {}
        for key in keys:
            row[f"{group}.{key}"] = _number(values.get(key))
        for key in sorted(set(values) - set(keys)):
            row[f"{group}.{key}"] = _number(values[key])
    for key, value in sorted((record.get("drive") or {}).items()):
        if isinstance(value, (int, float, bool)) or value is None:
            row[f"drive.{key}"] = _number(value)
    row["message"] = record.get("message", "")
    return row


def trace_rows(record: dict[str, Any], trace: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per-iteration rows (scenario, method, seed, iter, wall_s s, objective, violation, extras) of a run."""
    rows = []
    for entry in trace:
        row = {"scenario": record["scenario"], "method": record["method"], "seed": int(record["seed"])}
        for key, value in entry.items():
            if isinstance(value, (int, float, np.floating, np.integer, bool)):
                row[key] = float(value)
        rows.append(row)
    return rows


def columns(rows: Sequence[dict[str, Any]], leading: Sequence[str]) -> list[str]:
    """The union of the rows' keys: ``leading`` first, the rest in first-seen order, message last."""
    seen = list(leading)
    for row in rows:
        for key in row:
            if key not in seen:
                seen.append(key)
    if "message" in seen:
        seen.remove("message")
        seen.append("message")
    return seen


def run_columns(rows: Sequence[dict[str, Any]]) -> list[str]:
    """runs.csv columns: the standard ones (always) then any extra keys found in ``rows``."""
    standard = list(SCALAR_KEYS)
    for group, keys in (("metrics", METRIC_KEYS), ("residuals", RESIDUAL_KEYS), ("timings", TIMING_KEYS)):
        standard += [f"{group}.{k}" for k in keys]
    return columns(rows, standard)


# ----------------------------------------------------------------------------- atomic files
def check_writable(folder: Path) -> None:
    """Create ``folder`` and write a probe file in it; OSError naming the folder when that fails
    (checked before any work, not found out after it)."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise OSError(f"output folder {folder} is not writable: {err.strerror or err}") from None


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary path beside ``path`` (same suffix, so writers that read it pick the format) that
    replaces ``path`` with ``os.replace`` when the block ends without an exception; removed otherwise."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # a fresh name, created by the writer itself (so the folder's usual permissions apply)
    tmp = path.parent / f".{path.stem}.{os.getpid()}.{secrets.token_hex(4)}.tmp{path.suffix}"
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_csv(path: Path, rows: Sequence[dict[str, Any]], header: Sequence[str]) -> Path:
    """Write ``rows`` under ``header`` atomically; a missing key is written as NaN."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(header), restval="nan")
        writer.writeheader()
        writer.writerows(rows)
    return Path(path)


def read_csv(path: Path) -> list[dict[str, str]]:
    """The rows of a CSV file written by :func:`write_csv` (values as strings)."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# ----------------------------------------------------------------------------- JSON
def jsonable(value: Any) -> Any:
    """``value`` with numpy scalars/arrays turned into Python and non-finite floats into None."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if value is None or isinstance(value, str):
        return value
    return str(value)


def write_json(path: Path, data: Any) -> Path:
    """Write ``data`` as strict JSON (non-finite numbers as null), atomically."""
    return write_text(path, json.dumps(jsonable(data), indent=1, allow_nan=False))


def results_document(scenarios: dict[str, dict], records: Sequence[dict[str, Any]],
                     planned: int | None = None, complete: bool = True) -> dict[str, Any]:
    """The results.json document; ``scenarios`` maps scenario name -> ``Scenario.to_dict()``.

    planned: how many runs the sweep holds (default: ``len(records)``); complete: False when the
    sweep was interrupted before every planned run finished.
    """
    single = next(iter(scenarios.values())) if len(scenarios) == 1 else None
    return {"complete": bool(complete), "planned": int(len(records) if planned is None else planned),
            "scenario": single, "scenarios": scenarios, "runs": list(records)}


# ----------------------------------------------------------------------------- journal
JOURNAL = "runs.jsonl"


class Journal:
    """Append-only ``runs.jsonl``: one JSON line per finished (or interrupted) run, flushed and synced
    to disk before :meth:`append` returns, so that a crash loses no finished run."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def append(self, entry: dict[str, Any]) -> None:
        line = json.dumps(jsonable(entry), allow_nan=False)
        with open(self.path, "a") as fh:
            fh.write(line + "\n")
            fh.flush()
            os.fsync(fh.fileno())


def read_journal(path: Path) -> list[dict[str, Any]]:
    """The entries of a ``runs.jsonl`` (none when it does not exist); a line that does not parse (a
    torn write at a crash) is skipped."""
    path = Path(path)
    if not path.is_file():
        return []
    entries = []
    for line in path.read_text().splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(entry, dict):
            entries.append(entry)
    return entries


def load_results(path: Path) -> dict[str, Any]:
    """Read a results.json (a file or the folder holding it)."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.json"
    return json.loads(path.read_text())


# ----------------------------------------------------------------------------- experiment
def package_versions(names: Iterable[str] = PACKAGES) -> dict[str, str | None]:
    """Installed distribution versions (None when not installed)."""
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_revision(repo: Path | None = None) -> dict[str, Any]:
    """The commit and whether the tree has uncommitted changes; None values outside a git checkout."""
    repo = repo or Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=repo,
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": rev, "dirty": bool(dirty)}


def experiment_record(
    *,
    seeds: Sequence[int],
    configs: dict[str, dict[str, Any]],
    settings: dict[str, Any],
    argv: Sequence[str] | None = None,
) -> dict[str, Any]:
    """What it takes to reproduce a run: versions, git revision, host, seeds, configs, settings, command."""
    import torch

    return {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.executable).name, "-m", "compare.run", *(argv if argv is not None
                                                                              else sys.argv[1:])]),
        "git": git_revision(),
        "versions": package_versions(),
        "python": sys.version.split()[0],
        "host": {
            "node": platform.node(),
            "platform": platform.platform(),
            "machine": platform.machine(),
            "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
        },
        "seeds": [int(s) for s in seeds],
        "settings": settings,
        "configs": configs,
    }


def write_all(
    out_dir: Path,
    scenarios: dict[str, dict],
    records: Sequence[dict[str, Any]],
    traces: Sequence[dict[str, Any]],
    experiment: dict[str, Any],
    planned: int | None = None,
    complete: bool = True,
) -> dict[str, Path]:
    """Write results.json, runs.csv, trace.csv and experiment.json into ``out_dir`` (created), each
    atomically; ``planned`` / ``complete`` as in :func:`results_document`."""
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = [flat_row(r) for r in records]
    return {
        "results": write_json(out_dir / "results.json",
                              results_document(scenarios, records, planned, complete)),
        "runs": write_csv(out_dir / "runs.csv", rows, run_columns(rows)),
        "trace": write_csv(out_dir / "trace.csv", traces, columns(traces, TRACE_KEYS)),
        "experiment": write_json(out_dir / "experiment.json", experiment),
    }
