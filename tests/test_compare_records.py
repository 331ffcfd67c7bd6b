"""Run records and tables of the comparison harness: flat rows, NaN for failures, median [min, max] cells."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from compare import records, tables
from compare.run import Group, Settings, parse_seeds, plan_sweep, prepare_folder
from dnfomp_nlp.planning import plan
from dnfomp_nlp.scenario import Scenario

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def real_result():
    """A real (short) plan on the crossing scenario: the Adam baseline, 30 poses, 120 iterations."""
    return plan("crossing", "adam", seed=0, n_poses=30, iterations=120)


def test_failed_run_flattens_to_a_full_row_of_nan():
    rec = records.failed_record("crossing", "ipopt", 3, ValueError("no route"))
    row = records.flat_row(rec)
    assert row["status"] == records.ERROR_STATUS and row["seed"] == 3 and row["method"] == "ipopt"
    assert row["message"] == "ValueError: no route"
    assert row["converged"] == 0.0 and row["finished"] == 1.0  # it raised: finished, not converged
    assert row["solved"] == 0.0 and row["solver_status"] == ""
    for key in records.run_columns([row]):
        if key not in ("scenario", "method", "seed", "status", "message", "converged", "finished", "solved",
                       "solver_status"):
            assert math.isnan(row[key]), key
    assert {f"metrics.{k}" for k in records.METRIC_KEYS} <= set(row)
    assert {f"timings.{k}" for k in records.TIMING_KEYS} <= set(row)


def test_real_run_record_roundtrips_and_flattens(real_result, tmp_path):
    rec = records.run_record(real_result, cost=123.0)
    assert rec["method"] == "adam" and rec["trajectory"] is not None
    assert len(rec["trajectory"]["x"]) == real_result.trajectory.n
    row = records.flat_row(rec)
    assert row["metrics.length"] == pytest.approx(real_result.metrics["length"])
    assert row["collision_free"] == float(real_result.collision_free)
    assert row["cost"] == 123.0
    failed = records.failed_record("crossing", "ipopt", 0, "RuntimeError: boom")
    rows = [row, records.flat_row(failed)]
    path = records.write_csv(tmp_path / "runs.csv", rows, records.run_columns(rows))
    back = records.read_csv(path)
    assert len(back) == 2  # one row per run, the failed one included
    assert back[1]["status"] == "error" and back[1]["metrics.length"] == "nan"
    assert float(back[0]["metrics.length"]) == pytest.approx(real_result.metrics["length"])
    records.write_json(tmp_path / "r.json", records.results_document({"crossing": {}}, [rec, failed]))
    doc = json.loads((tmp_path / "r.json").read_text())  # strict JSON: NaN/inf were written as null
    assert doc["runs"][1]["trajectory"] is None and doc["scenario"] == {}


def test_trace_rows_carry_the_run_identity(real_result):
    rec = records.run_record(real_result)
    rows = records.trace_rows(rec, real_result.trace)
    assert len(rows) == len(real_result.trace) > 0
    assert all(r["method"] == "adam" and r["seed"] == 0 for r in rows)
    assert {"iter", "wall_s", "objective", "violation"} <= set(rows[0])


def test_jsonable_turns_non_finite_into_null():
    assert records.jsonable({"a": math.inf, "b": np.float64(math.nan), "c": np.int64(2), "d": [1.5]}) == \
        {"a": None, "b": None, "c": 2, "d": [1.5]}


def test_median_and_range_cells():
    assert tables.summarise([3.0, 1.0, math.nan, 2.0]) == (2.0, 1.0, 3.0, 3)
    assert tables.format_cell([3.0, 1.0, 2.0], "{:.2f}") == "2.00 [1.00, 3.00]"
    assert tables.format_cell([2.0, 2.0], "{:.1f}") == "2.0"
    assert tables.format_cell([5.0], "{:.0f}") == "5"
    assert tables.format_cell([math.nan, math.nan], "{:.1f}") == "-"
    rows = [{"collision_free": 1.0}, {"collision_free": 0.0}, {"collision_free": math.nan}]
    assert tables.format_count(rows, "collision_free") == "1/3"


def test_report_lists_every_method_and_the_failures(real_result):
    rows = [records.flat_row(records.run_record(real_result)),
            records.flat_row(records.failed_record("crossing", "ipopt", 0, "RuntimeError: boom"))]
    text = tables.full_report(rows, "Scenario 'crossing'", ["a footer"], ["adam", "ipopt"])
    lines = text.splitlines()
    assert any(line.startswith("adam ") for line in lines)
    assert any(line.startswith("ipopt ") and "0/1" in line for line in lines)
    assert "ipopt seed 0: RuntimeError: boom" in text and "a footer" in text
    assert "time s" in text and "AOL" in text and "collision-free" in text


def test_seeds_parsing():
    assert parse_seeds("3") == [0, 1, 2]
    assert parse_seeds("0,4,7") == [0, 4, 7]
    for bad in ("0", "-1", "a", "1,1", "2.5"):
        with pytest.raises(ValueError):
            parse_seeds(bad)


def _walled_scenario() -> Scenario:
    """A map cut in two by a wall from edge to edge: A* finds no route."""
    return Scenario.from_dict({
        "name": "walled",
        "bounds": [0.0, 0.0, 60.0, 30.0],
        "static_obstacles": [[[28.0, 0.0], [32.0, 0.0], [32.0, 30.0], [28.0, 30.0]]],
        "ego": {"length": 4.9, "width": 1.9, "wheelbase": 2.9, "max_curvature": 0.2,
                "desired_speed": 40.0 / 3.6},
        "start": {"x": 8.0, "y": 15.0, "theta": 0.0},
        "goal": {"x": 52.0, "y": 15.0, "theta": 0.0},
        "moving_obstacles": [],
    })


def _settings(**kw) -> Settings:
    return Settings(methods=["adam", "ipopt"], seeds=[0, 1], n_poses=20, options={"adam": {}, "ipopt": {}},
                    **kw)


def test_a_fixed_scenario_without_an_astar_start_is_bad_input_before_any_run():
    scenario = _walled_scenario()
    with pytest.raises(ValueError, match="walled.*no initial path"):
        plan_sweep([Group("walled", lambda _seed: scenario, shared=True)], _settings())


def test_a_per_seed_map_that_cannot_start_is_recorded_as_failed_for_every_method():
    scenario = _walled_scenario()
    planned = plan_sweep([Group("random", lambda _seed: scenario, shared=False)], _settings())
    assert planned.specs == []  # nothing to run
    failed = planned.failed["random"]
    assert sorted((r["method"], r["seed"]) for r in failed) == [("adam", 0), ("adam", 1), ("ipopt", 0),
                                                                 ("ipopt", 1)]
    assert all(r["status"] == "no_path" and "no initial path" in r["message"] for r in failed)
    rows = [records.flat_row(r) for r in failed]
    assert all(math.isnan(r["metrics.length"]) for r in rows)


def test_interrupted_record_is_flagged_not_finished():
    rec = records.failed_record("crossing", "ipopt", 1, "interrupted (Ctrl-C) after 0.4 s",
                                status=records.INTERRUPTED_STATUS)
    assert rec["status"] == "interrupted" and rec["finished"] is False and rec["trajectory"] is None
    assert records.flat_row(rec)["finished"] == 0.0
    done = records.failed_record("crossing", "ipopt", 1, "RuntimeError: boom")
    assert done["finished"] is True  # an error is a finished run
    text = tables.full_report([records.flat_row(rec)], "t", methods=["ipopt"])
    assert "ipopt seed 1: interrupted" in text


def test_atomic_write_leaves_the_old_file_when_the_writer_fails(tmp_path):
    target = records.write_json(tmp_path / "results.json", {"old": 1})
    with pytest.raises(RuntimeError), records.atomic_path(target) as tmp:
        tmp.write_text('{"new": ')  # half written
        raise RuntimeError("interrupted while writing")
    assert json.loads(target.read_text()) == {"old": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]  # no temporary file left
    records.write_json(target, {"new": 2})
    assert json.loads(target.read_text()) == {"new": 2}


def test_journal_appends_and_skips_a_torn_last_line(tmp_path):
    journal = records.Journal(tmp_path / "runs.jsonl")
    journal.append({"method": "adam", "seed": 0, "x": math.nan})
    journal.append({"method": "ipopt", "seed": 0})
    with open(journal.path, "a") as fh:
        fh.write('{"method": "sqp')  # a crash in the middle of a write
    back = records.read_journal(journal.path)
    assert [(e["method"], e["seed"]) for e in back] == [("adam", 0), ("ipopt", 0)]
    assert back[0]["x"] is None  # strict JSON
    assert records.read_journal(tmp_path / "missing.jsonl") == []


def test_an_earlier_run_is_removed_when_a_new_one_starts(tmp_path):
    for name in ("results.json", "runs.csv", "paths.png", "runs.jsonl"):
        (tmp_path / name).write_text("old")
    (tmp_path / "mine.txt").write_text("not ours")
    assert prepare_folder(tmp_path, resume=False) == {}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.txt"]


def test_resume_keeps_the_finished_runs_of_the_journal(tmp_path):
    journal = records.Journal(tmp_path / "runs.jsonl")
    journal.append({"run_key": "a", "status": "solved", "method": "adam", "seed": 0})
    journal.append({"run_key": "b", "status": "interrupted", "method": "adam", "seed": 1})
    (tmp_path / "results.json").write_text("{}")
    kept = prepare_folder(tmp_path, resume=True)
    assert set(kept) == {"a"}  # an interrupted run is run again
    assert not (tmp_path / "results.json").exists() and (tmp_path / "runs.jsonl").exists()
