"""The command a user runs first: ``python -m compare.run --quick`` end to end, and bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import matplotlib.image as mpimg
import pytest

from compare import records
from compare.peers import register_peers
from compare.run import main
from dnfomp_nlp.registry import METHODS

register_peers()
# the fastest real methods: the Adam baseline (short), and the OMPL peer when its extra is installed
METHODS_UNDER_TEST = ["adam", *(["ompl"] if "ompl" in METHODS else [])]


def _run(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "compare.run", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    proc = _run("--scenario", "crossing", "--quick", "--methods", ",".join(METHODS_UNDER_TEST),
                "--set", "adam.iterations=150", "--n-poses", "30", "--animate", "--out", str(out))
    return proc, out


def test_quick_run_succeeds_and_prints_the_table(quick_run):
    proc, _ = quick_run
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    for text in ("time s", "length m", "cusps", "AOL", "collision-free", "clearance to car m",
                 "field share %"):
        assert text in proc.stdout
    for method in METHODS_UNDER_TEST:
        assert any(line.startswith(method + " ") for line in proc.stdout.splitlines()), method


def test_quick_run_writes_records_with_their_schema(quick_run):
    _, out = quick_run
    doc = json.loads((out / "results.json").read_text())
    assert set(doc) == {"complete", "planned", "scenario", "scenarios", "runs"}
    assert doc["complete"] is True and doc["planned"] == len(METHODS_UNDER_TEST)
    journal = records.read_journal(out / "runs.jsonl")  # every run journaled as it finished
    assert [(e["method"], e["seed"]) for e in journal] == [(m, 0) for m in METHODS_UNDER_TEST]
    assert all(e["run_key"] and e["trace"] for e in journal if e["method"] == "adam")
    assert doc["scenario"]["name"] == "crossing" and doc["scenario"]["moving_obstacles"]
    assert [(r["method"], r["seed"]) for r in doc["runs"]] == [(m, 0) for m in METHODS_UNDER_TEST]
    for run in doc["runs"]:
        assert {"method", "seed", "status", "collision_free", "metrics", "residuals", "timings", "iterations",
                "objective", "rounds", "message", "trajectory", "finished", "run_key", "host",
                "jobs_on_host"} <= set(run)
        assert run["finished"] is True and run["jobs_on_host"] == 1
        assert set(run["trajectory"]) == {"x", "y", "theta", "t"} and len(run["trajectory"]["x"]) == 30
    rows = records.read_csv(out / "runs.csv")
    assert len(rows) == len(METHODS_UNDER_TEST)
    for col in ("method", "seed", "status", "collision_free", "metrics.length", "metrics.aol",
                "residuals.nonholonomic", "timings.total", "timings.field_training", "iterations", "cost"):
        assert col in rows[0], col
    trace = records.read_csv(out / "trace.csv")
    assert trace and {"method", "seed", "iter", "wall_s", "objective", "violation"} <= set(trace[0])
    assert {r["method"] for r in trace} >= {"adam"}
    exp = json.loads((out / "experiment.json").read_text())
    assert exp["seeds"] == [0] and set(exp["configs"]) == set(METHODS_UNDER_TEST)
    assert exp["versions"]["torch"] and exp["versions"]["casadi"] and "commit" in exp["git"]
    assert exp["configs"]["adam"]["solver"]["iterations"] == 150  # --set adam.iterations: a unique leaf


def test_quick_run_draws_the_figures(quick_run):
    _, out = quick_run
    for name in ("paths.png", "speeds.png", "convergence.png", "field_slice.png"):
        img = mpimg.imread(out / name)
        assert img.shape[0] > 300 and img.shape[1] > 400, name
        assert img[..., :3].std() > 0.05, f"{name} looks blank"
    gif = out / "animation.gif"
    assert gif.stat().st_size > 20_000
    assert not [p.name for p in out.iterdir() if ".tmp" in p.name]  # every file renamed into place


def test_unknown_scenario_is_one_line_exit_2_without_traceback():
    proc = _run("--scenario", "atlantis", timeout=60.0)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "atlantis" in lines[0] and "Traceback" not in proc.stderr


@pytest.mark.parametrize("argv, needle", [
    (["--scenario", "crossing", "--methods", "warp_drive"], "warp_drive"),
    (["--scenario", "missing_file.json"], "does not exist"),
    (["--scenario", "crossing", "--seeds", "0"], "--seeds"),
    (["--scenario", "crossing", "--seeds", "one,two"], "--seeds"),
    (["--scenario", "crossing", "--methods", "adam", "--set", "adam.no_such_option=1"], "no_such_option"),
])
def test_bad_input_is_one_line_exit_2(argv, needle, capsys, tmp_path):
    assert main([*argv, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


def test_a_scenario_failing_validation_is_one_line_exit_2(capsys, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "bad", "bounds": [0, 0, -1, 10]}))
    assert main(["--scenario", str(bad), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "scenario" in err[0]


def test_missing_required_argument_is_one_line_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main([])
    assert exc.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
