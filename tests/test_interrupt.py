"""Ctrl-C: the flag and its SIGINT contexts, and a real SIGINT sent to ``compare.run`` in every phase."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from compare import records
from formulations import interrupt


def _sigint() -> None:
    os.kill(os.getpid(), signal.SIGINT)


def _spin(seconds: float) -> None:
    """Python code running (where a signal handler gets its turn), as a solver's loop would."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pass


@pytest.fixture(autouse=True)
def _clean_flag():
    interrupt.clear()
    before = signal.getsignal(signal.SIGINT)
    yield
    interrupt.clear()
    assert signal.getsignal(signal.SIGINT) is before  # every context restored the handler


def test_deferring_only_sets_the_flag_and_raises_on_leaving():
    seen = []
    with pytest.raises(KeyboardInterrupt), interrupt.deferring():
        _sigint()
        _spin(0.05)
        seen.append(interrupt.requested())  # the code inside kept running, and can see the request
    assert seen == [True]
    assert not interrupt.requested()  # delivered, so cleared: the next solve starts afresh


def test_a_second_sigint_while_deferring_raises_at_once():
    reached = []
    with pytest.raises(KeyboardInterrupt), interrupt.deferring():
        _sigint()
        _spin(0.05)
        _sigint()
        _spin(0.5)
        reached.append("end of block")
    assert reached == []


def test_noting_raises_at_once_and_a_swallowed_interrupt_still_stops():
    with pytest.raises(KeyboardInterrupt), interrupt.noting():
        try:  # what CasADi does with a KeyboardInterrupt raised in a Python callback
            _sigint()
            _spin(0.5)
        except KeyboardInterrupt:
            pass
        # it went on, but the flag survived: leaving the context raises
    assert not interrupt.requested()


def test_an_error_caused_by_a_swallowed_interrupt_becomes_keyboardinterrupt():
    with pytest.raises(KeyboardInterrupt) as info, interrupt.noting():
        interrupt.request()
        raise RuntimeError("Error in Function::call for 'f': KeyboardInterrupt")
    assert isinstance(info.value.__cause__, RuntimeError)


def test_no_request_no_interrupt():
    with interrupt.deferring(), interrupt.noting():
        _spin(0.01)
    interrupt.check()  # nothing pending


def test_outside_the_main_thread_a_request_is_still_honoured():
    out = {}

    def worker():
        try:
            with interrupt.deferring():  # no handler can be installed here; the flag still works
                interrupt.request()
            out["result"] = "returned"
        except KeyboardInterrupt:
            out["result"] = "interrupted"

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert out["result"] == "interrupted"


# ----------------------------------------------------------------------------- compare.run, for real
# The child runs compare.run with one phase function wrapped so that it says on stderr when that
# phase starts and whether KeyboardInterrupt left it; the parent sends SIGINT on the first line.
_CHILD = r"""
import importlib, sys, time
target, argv = sys.argv[1], sys.argv[2:]
module_name, _, attr = target.partition(":")
owner_name, _, method = attr.partition(".")
module = importlib.import_module(module_name)
owner = getattr(module, owner_name) if method else module
name = method or attr
real = getattr(owner, name)
def wrapped(*args, **kwargs):
    how = "returned"
    try:  # entered before the line is printed, so that the SIGINT cannot land outside it
        print("PHASE STARTED", flush=True, file=sys.stderr)
        return real(*args, **kwargs)
    except BaseException as err:  # KeyboardInterrupt, or CasADi's RuntimeError around a swallowed one
        how = type(err).__name__
        raise
    finally:
        print(f"PHASE ENDED {how} {time.monotonic():.6f}", flush=True, file=sys.stderr)
setattr(owner, name, wrapped)
from compare.run import main
sys.exit(main(argv))
"""


def _interrupt_in(phase: str, args: list[str], timeout: float = 120.0, delay: float = 0.0,
                  session: bool = False) -> tuple[int, str, float, float, int]:
    """Run compare.run, SIGINT it (``delay`` s) after ``phase`` starts; (exit code, stderr, seconds
    until the phase ended by an exception (inf if it returned), seconds until the process ended, pid).
    session: start it in its own session (process group = its pid), the SIGINT to it alone."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    # the child starts with SIGINT's default action, as from a terminal: a test run started in the
    # background of a non-interactive shell has SIGINT ignored, which children inherit (Python then
    # installs no KeyboardInterrupt handler and every interrupt test here fails)
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, phase, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, start_new_session=session,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    lines = []
    try:
        for line in proc.stderr:
            lines.append(line)
            if line.startswith("PHASE STARTED"):
                break
        time.sleep(delay)
        sent = time.monotonic()
        proc.send_signal(signal.SIGINT)
        _, rest = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    ended = time.monotonic() - sent
    err = "".join(lines) + rest
    ends = [x.split() for x in err.splitlines() if x.startswith("PHASE ENDED")]
    stop = float(ends[0][3]) - sent if ends and ends[0][2] != "returned" else float("inf")
    return proc.returncode, err, stop, ended, proc.pid


def _check_interrupted_outputs(out, finished: list[str], interrupted: str) -> None:
    doc = json.loads((out / "results.json").read_text())
    assert doc["complete"] is False
    by_method = {r["method"]: r for r in doc["runs"]}
    for method in finished:  # the runs that ended before the Ctrl-C stay recorded, as finished
        assert by_method[method]["finished"] is True and by_method[method]["trajectory"], method
    stopped = by_method[interrupted]
    assert stopped["status"] == records.INTERRUPTED_STATUS and stopped["finished"] is False
    assert stopped["trajectory"] is None
    journal = records.read_journal(out / "runs.jsonl")
    assert [e["method"] for e in journal] == [*finished, interrupted]
    assert "INTERRUPTED" in (out / "table.txt").read_text()
    assert not (out / "paths.png").exists()  # no figure drawn from an unfinished sweep


QUICK = ["--scenario", "crossing", "--seeds", "1", "--n-poses", "40"]


def test_sigint_during_the_ipopt_solve_stops_it_and_records_the_run(tmp_path):
    # a long solve: a tolerance IPOPT never reaches and a large iteration budget
    code, err, stop_s, end_s, _ = _interrupt_in(
        "formulations.ipopt:solve",
        [*QUICK, "--methods", "adam,ipopt", "--set", "adam.iterations=30", "--set", "ipopt.max_iter=100000",
         "--set", "ipopt.tol=1e-14", "--set", "ipopt.acceptable_tol=1e-14", "--out", str(tmp_path)])
    assert code == 130, err
    assert "KeyboardInterruptException" not in err  # CasADi did not swallow it
    assert stop_s < 2.0, f"the solve went on for {stop_s:.2f} s after SIGINT"
    assert end_s < 20.0
    _check_interrupted_outputs(tmp_path, ["adam"], "ipopt")


@pytest.mark.slow
@pytest.mark.parametrize("phase, method, extra", [
    ("field.training:FieldTrainer.train_to_accuracy", "ipopt",
     ["--set", "ipopt.field_model=scenario", "--set", "ipopt.target_accuracy=0.9999",
      "--set", "ipopt.train_max_steps=100000"]),
    # the factored model's one-off map field (a step count no cached field has: it trains)
    ("field.map_field:train_map_field", "ipopt", ["--set", "ipopt.factored.map.steps=1000000"]),
    ("formulations.sqp_osqp:solve", "sqp_osqp", ["--set", "sqp_osqp.max_iter=100000",
                                                  "--set", "sqp_osqp.tol_stationarity=1e-15"]),
    ("dnfomp_nlp.planners_adam:solve", "adam", ["--set", "adam.iterations=100000"]),
])
def test_sigint_in_every_phase_of_a_run(tmp_path, phase, method, extra):
    args = [*QUICK, "--methods", method, *extra, "--out", str(tmp_path)]
    code, err, stop_s, *_ = _interrupt_in(phase, args)
    assert code == 130, err
    assert stop_s < 2.0, f"{phase} went on for {stop_s:.2f} s after SIGINT"
    _check_interrupted_outputs(tmp_path, [], method)


@pytest.mark.slow
def test_sigint_before_any_run_exits_130_and_records_nothing(tmp_path):
    code, err, stop_s, *_ = _interrupt_in("dnfomp_nlp.planning:initial_path",
                                         [*QUICK, "--methods", "adam", "--out", str(tmp_path)])
    assert code == 130 and "before any run" in err, err
    assert stop_s < 2.0
    assert not (tmp_path / "results.json").exists() and not (tmp_path / "runs.jsonl").exists()


def _group_gone(pgid: int, within_s: float) -> bool:
    """Whether the process group ``pgid`` empties within ``within_s`` (it is killed if it does not)."""
    end = time.monotonic() + within_s
    while time.monotonic() < end:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.2)
    os.killpg(pgid, signal.SIGKILL)
    return False


@pytest.mark.slow
def test_sigint_stops_a_sweep_on_worker_processes(tmp_path):
    # the SIGINT goes to the main process only (as from `kill -INT`): it forwards it to its workers
    code, err, _, end_s, pid = _interrupt_in(
        "compare.sweep:run_processes",
        [*QUICK, "--seeds", "3", "--methods", "adam", "--set", "adam.iterations=100000", "--jobs", "2",
         "--out", str(tmp_path)], delay=12.0, session=True)
    assert code == 130, err
    assert _group_gone(pid, within_s=10.0)  # no worker left behind (an exited one may linger as a zombie)
    assert end_s < 20.0
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["complete"] is False and doc["planned"] == 3
    statuses = [r["status"] for r in doc["runs"]]
    # the two runs in progress report themselves interrupted; the third never started: not recorded
    assert statuses == ["interrupted", "interrupted"], statuses
    assert all(r["jobs_on_host"] == 2 for r in doc["runs"])


@pytest.mark.slow
def test_sigint_stops_a_sweep_on_a_dask_cluster_which_keeps_working(tmp_path):
    distributed = pytest.importorskip("distributed")
    from compare.run import main

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  env={"OMP_NUM_THREADS": "1"}) as cluster:
        address = cluster.scheduler_address
        code, err, _, end_s, _ = _interrupt_in(
            "compare.sweep:run_dask",
            [*QUICK, "--seeds", "3", "--methods", "adam", "--set", "adam.iterations=100000",
             "--dask", address, "--out", str(tmp_path / "stopped")], delay=10.0)
        assert code == 130, err
        assert end_s < 15.0
        doc = json.loads((tmp_path / "stopped" / "results.json").read_text())
        assert doc["complete"] is False
        # the two runs in progress stopped at the workers' next Adam iteration; the third never ran
        assert [r["status"] for r in doc["runs"]] == ["interrupted", "interrupted"]
        # the same cluster runs the next sweep (no stale interrupt, no leftover task)
        assert main([*QUICK, "--methods", "adam", "--n-poses", "20", "--set", "adam.iterations=20", "--dask",
                     address, "--out", str(tmp_path / "next")]) == 0
        runs = json.loads((tmp_path / "next" / "results.json").read_text())["runs"]
        assert [r["finished"] for r in runs] == [True]
