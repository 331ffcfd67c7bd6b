"""``python -m compare.sensitivity --quick`` end to end (real adam and IPOPT runs), measures, bad input."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import matplotlib.image as mpimg
import numpy as np
import pytest

from compare import records
from compare.sensitivity import QUICK_RATIOS, coefficient_of_variation, parse_ratios, weights_for

METHODS = ("adam", "ipopt")
COLUMNS = ("scenario", "method", "ratio", "seed", "w_time", "w_vel", "status", "success", "converged",
           "collision_free", "metrics.length", "metrics.max_curvature", "metrics.normalized_curvature",
           "metrics.aol", "metrics.duration", "metrics.mean_speed", "metrics.max_speed_error", "dt_cv",
           "ds_cv", "min_clearance_moving", "wall_s", "message")


def _run(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "compare.sensitivity", *args], capture_output=True,
                          text=True, timeout=timeout, env=env)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("sensitivity")
    return _run("--scenario", "crossing", "--methods", ",".join(METHODS), "--quick", "--out", str(out)), out


def test_quick_sweep_prints_a_row_per_method_and_ratio(quick):
    proc, _ = quick
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    firsts = [line.split()[:2] for line in proc.stdout.splitlines()]
    for method in METHODS:
        for ratio in QUICK_RATIOS:
            assert [method, f"{ratio:g}"] in firsts, (method, ratio)


def test_quick_sweep_writes_one_csv_row_per_run_with_the_columns(quick):
    _, out = quick
    rows = records.read_csv(out / "sensitivity.csv")
    assert sorted((r["method"], float(r["ratio"]), int(r["seed"])) for r in rows) == sorted(
        (m, r, 0) for m in METHODS for r in QUICK_RATIOS)
    for col in COLUMNS:
        assert col in rows[0], col
    for row in rows:
        assert float(row["w_vel"]) == 100.0
        assert float(row["w_time"]) == pytest.approx(float(row["ratio"]) * 100.0)
        # success is the conjunction the brief defines: converged and collision-free by the exact geometry
        both = float(row["converged"]) == 1.0 and float(row["collision_free"]) == 1.0
        assert float(row["success"]) == float(both)


def test_json_runs_carry_trajectories_whose_measures_match_the_csv(quick):
    _, out = quick
    doc = json.loads((out / "sensitivity.json").read_text())
    assert doc["scenario"]["name"] == "crossing"
    assert doc["settings"]["ratios"] == list(QUICK_RATIOS) and doc["settings"]["n_poses"] == 40
    assert "compare.sensitivity" in doc["experiment"]["command"]
    assert len(doc["runs"]) == len(METHODS) * len(QUICK_RATIOS)
    for run in doc["runs"]:
        tr = run["trajectory"]
        assert len(tr["x"]) == 40
        t = np.asarray(tr["t"])
        assert run["dt_cv"] == pytest.approx(np.std(np.diff(t)) / np.mean(np.diff(t)), abs=1e-12)
        ds = np.hypot(np.diff(tr["x"]), np.diff(tr["y"]))
        assert run["ds_cv"] == pytest.approx(np.std(ds) / np.mean(ds), abs=1e-12)
        assert run["metrics"]["length"] == pytest.approx(float(np.sum(ds)), rel=1e-9)


def test_quick_sweep_writes_a_readable_figure(quick):
    _, out = quick
    image = mpimg.imread(out / "sensitivity.png")
    assert image.shape[0] > 400 and image.shape[1] > 800
    assert (out / "table.txt").read_text().startswith("Sensitivity to w_time / w_vel")


@pytest.mark.parametrize("args, needle", [
    (["--methods", "adam,nosuch"], "unknown method 'nosuch'"),
    (["--scenario", "atlantis"], "unknown scenario 'atlantis'"),
    (["--ratios", "0.1,0"], "positive"),
    (["--ratios", "1,-3"], "positive"),
    (["--methods", "nfomp"], "static"),
])
def test_bad_input_is_one_line_and_exit_2(args, needle, tmp_path):
    proc = _run("--quick", "--out", str(tmp_path / "out"), *args, timeout=60.0)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert needle in proc.stderr
    assert not (tmp_path / "out" / "sensitivity.csv").exists()


def test_parse_ratios_and_weights():
    assert parse_ratios("0.1, 1,10") == [0.1, 1.0, 10.0]
    for bad in ("", "a", "1,1", "inf", "nan", "-1"):
        with pytest.raises(ValueError):
            parse_ratios(bad)
    w = weights_for(3.0, 100.0)
    assert (w.time, w.vel, w.dist, w.col) == (300.0, 100.0, 50.0, 5e4)  # the rest stays Table I


def test_coefficient_of_variation_known_values():
    assert coefficient_of_variation(np.full(5, 0.7)) == 0.0
    assert coefficient_of_variation(np.array([1.0, 3.0])) == pytest.approx(0.5)  # std 1, mean 2
    assert math.isnan(coefficient_of_variation(np.array([])))
