"""Parallel sweeps: worker processes and a Dask cluster give the serial run's records; --resume;
the defaults a worker relies on (one torch thread, a cheap ``import dnfomp_nlp``)."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys

import pytest

from compare import records, sweep
from compare.run import main

# short real runs: the Adam baseline (few iterations) and IPOPT, on a small trajectory
QUICK = ["--n-poses", "30", "--set", "adam.iterations=60", "--set", "ipopt.max_iter=150", "--no-time-limits"]


def _runs(folder) -> list[dict]:
    return json.loads((folder / "results.json").read_text())["runs"]


def _sweep(tmp_path, name: str, *argv: str, quick=QUICK):
    out = tmp_path / name
    assert main([*argv, *quick, "--out", str(out)]) == 0
    return out


def test_an_outcome_is_plain_data_that_pickles():
    from dnfomp_nlp.astar import astar_trajectory
    from dnfomp_nlp.scenarios import SCENARIOS

    scenario = SCENARIOS["crossing"]()
    spec = sweep.RunSpec(index=0, label="crossing", scenario=scenario, method="adam", seed=0, n_poses=20,
                         options={"iterations": 20}, initial=astar_trajectory(scenario, n_poses=20), key="k",
                         keep_field=True)
    spec = pickle.loads(pickle.dumps(spec))  # what a worker receives
    outcome = pickle.loads(pickle.dumps(sweep.execute(spec)))  # what comes back
    assert outcome.record["method"] == "adam" and outcome.record["run_key"] == "k"
    assert outcome.record["trajectory"] and outcome.trace
    field = sweep.field_from_bytes(outcome.field_blob)
    assert sum(p.numel() for p in field.parameters()) > 1000


def test_record_differences_ignores_only_where_and_when():
    a = {"scenario": "s", "method": "m", "seed": 0, "trajectory": {"x": [1.0]}, "timings": {"total": 1.0},
         "jobs_on_host": 1, "host": "a"}
    b = {**a, "timings": {"total": 9.0}, "jobs_on_host": 4, "host": "b"}
    assert sweep.record_differences([a], [b]) == []
    c = {**b, "trajectory": {"x": [1.0 + 1e-12]}}
    assert sweep.record_differences([a], [c]) == ["('s', 'm', 0): trajectory differs"]
    assert sweep.record_differences([a], []) == ["('s', 'm', 0): only in the first"]


@pytest.mark.slow
def test_a_dask_local_cluster_sweep_gives_the_serial_records(tmp_path):
    distributed = pytest.importorskip("distributed")
    argv = ["--scenario", "crossing", "--methods", "adam,ipopt", "--seeds", "1"]
    serial = _runs(_sweep(tmp_path, "serial", *argv))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  env={"OMP_NUM_THREADS": "1"}) as cluster:
        out = _sweep(tmp_path, "dask", *argv, "--dask", cluster.scheduler_address)
    on_dask = _runs(out)
    assert sweep.record_differences(serial, on_dask) == []
    assert all(r["jobs_on_host"] == 2 for r in on_dask)  # two single-thread workers on this machine
    assert all(r["jobs_on_host"] == 1 for r in serial)
    assert (out / "field_slice.png").exists()  # the field came back from a worker as bytes


@pytest.mark.slow
def test_four_worker_processes_give_the_serial_trajectories(tmp_path):
    """The target: 3 scenarios x 2 methods x 2 seeds on 4 processes, the same records as serially."""
    # the per-plan scenario field: three maps' one-off map fields (about 40 s each) are not what this
    # tests; the default factored model goes through workers in the Dask test above
    argv = ["--scenario", "all", "--methods", "adam,ipopt", "--seeds", "2", "--set", "ipopt.n_rounds=2",
            "--set", "ipopt.field_model=scenario"]
    serial, parallel = _sweep(tmp_path, "serial", *argv), _sweep(tmp_path, "jobs4", *argv, "--jobs", "4")
    names = sorted(p.name for p in serial.iterdir())
    assert names == ["crossing", "downtown", "overpass"]
    for name in names:
        a, b = _runs(serial / name), _runs(parallel / name)
        assert len(a) == len(b) == 4
        assert sweep.record_differences(a, b) == []
        assert all(r["jobs_on_host"] == 4 for r in b)


@pytest.mark.slow
def test_resume_runs_only_what_the_journal_lacks(tmp_path, capsys):
    argv = ["--scenario", "crossing", "--methods", "adam", "--seeds", "2", "--n-poses", "30"]
    out = _sweep(tmp_path, "run", *argv, quick=["--set", "adam.iterations=60"])
    first = _runs(out)
    journal = out / records.JOURNAL
    lines = journal.read_text().splitlines()
    journal.write_text(lines[0] + "\n")  # as if the sweep had stopped after its first run
    capsys.readouterr()
    assert main([*argv, "--set", "adam.iterations=60", "--out", str(out), "--resume"]) == 0
    assert "--resume: 1 of 2 runs already recorded, 1 to run" in capsys.readouterr().out
    again = _runs(out)
    assert sweep.record_differences(first, again) == []
    assert again[0]["timings"] == first[0]["timings"]  # reused from the journal, not rerun
    assert len(records.read_journal(journal)) == 2
    # other settings are other runs: nothing is reused
    assert main([*argv, "--set", "adam.iterations=61", "--out", str(out), "--resume"]) == 0
    assert "--resume: 0 of 2 runs already recorded" in capsys.readouterr().out


def _python(code: str, **env: str) -> str:
    base = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "DNFOMP_TORCH_THREADS")}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**base, **env})
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip()


def test_import_dnfomp_nlp_loads_neither_torch_nor_casadi():
    assert _python("import sys, dnfomp_nlp; print('torch' in sys.modules, 'casadi' in sys.modules)") == \
        "False False"
    # the public names load on first use
    names = _python("import dnfomp_nlp; print('ipopt' in dnfomp_nlp.METHODS, callable(dnfomp_nlp.plan), "
                    "'crossing' in dnfomp_nlp.SCENARIOS, dnfomp_nlp.Trajectory.__name__)")
    assert names == "True True True Trajectory"


def test_torch_runs_one_thread_from_import_dnfomp_nlp_on():
    assert _python("import dnfomp_nlp, torch; print(torch.get_num_threads())") == "1"
    assert _python("import torch, dnfomp_nlp; print(torch.get_num_threads())") == "1"
    two = _python("import dnfomp_nlp, torch; print(torch.get_num_threads())", DNFOMP_TORCH_THREADS="2")
    assert two == "2"
    # the user's own setting afterwards stands
    assert _python("import dnfomp_nlp, torch; torch.set_num_threads(2); dnfomp_nlp.plan; "
                   "print(torch.get_num_threads())") == "2"
