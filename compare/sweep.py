"""Running a sweep of (scenario, method, seed) runs: in this process, in worker processes, or on Dask.

A run is a :class:`RunSpec` (picklable: the scenario, the method, the seed, typed options and the
shared A* start); :func:`execute` plans it and returns an :class:`Outcome` holding plain data (the
run record, the raw per-iteration trace and, when asked for, the trained field as bytes), because
``PlanResult`` itself does not pickle. Every executor calls ``sink(outcome)`` in the calling process
as each run ends, in completion order, so that the caller can journal it at once.

- :func:`run_serial`: one run after the other in this process.
- :func:`run_processes`: ``jobs`` worker processes (``spawn``: no state forked from the parent; each
  worker sets its own torch thread count).
- :func:`run_dask`: the runs as tasks on an existing ``dask.distributed`` cluster (the ``cluster``
  extra), e.g. ``Client("tcp://HOST:8786")`` or a ``LocalCluster``.

Each record says where it ran: ``host`` and ``jobs_on_host``, the number of runs that could run on
that machine at the same time (1 serially; min(jobs, runs) for worker processes; for Dask the
worker threads on that host, capped by the number of runs).

Ctrl-C: every executor returns ``True`` when it was interrupted. The run in progress then ends with
an ``interrupted`` record (workers get the SIGINT forwarded, Dask workers an interrupt request
through ``formulations.interrupt``); runs that had not started are left out (not recorded).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import platform
import signal
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from compare import records
from formulations import interrupt

#: seconds to wait for runs in progress to come back with their "interrupted" record after Ctrl-C
INTERRUPT_GRACE_S = 10.0


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep. options: typed method options (``compare.options.typed_options``).
    initial: the shared A* start (a ``Trajectory``); keep_field: send the trained field back (for the
    field figure). key: what ``--resume`` matches (scenario content, method, seed, settings)."""

    index: int
    label: str
    scenario: Any
    method: str
    seed: int
    n_poses: int
    options: dict[str, Any]
    initial: Any
    key: str
    keep_field: bool = False
    sweep_id: str = ""  # the sweep it belongs to (a Dask worker drops the runs of a cancelled sweep)
    solutions_dir: str | None = None  # a CommonRoad scenario: write the run's solution file here and check it


@dataclass
class Outcome:
    """What comes back from a run: plain, picklable data."""

    index: int
    record: dict[str, Any]
    trace: list[dict[str, Any]] = field(default_factory=list)
    field_blob: bytes | None = None
    worker: str | None = None


Sink = Callable[[Outcome], None]

# a worker process of run_processes stops taking runs after its first Ctrl-C (a long-lived Dask
# worker does not: the next sweep must find it working)
_POOL_WORKER = False
_STOPPED = False
# sweeps interrupted by Ctrl-C, as told to a (long-lived) Dask worker by cancel_sweep
_CANCELLED_SWEEPS: set[str] = set()


def cancel_sweep(sweep_id: str) -> None:
    """Run on a Dask worker after Ctrl-C: runs of ``sweep_id`` that start later do nothing, and the
    running ones are asked to stop (``formulations.interrupt``)."""
    _CANCELLED_SWEEPS.add(sweep_id)
    interrupt.request()


def execute(spec: RunSpec) -> Outcome | None:
    """Plan one run; a run that raises becomes an ``error`` record, Ctrl-C an ``interrupted`` one.

    Returns None (nothing recorded) in a worker process that was interrupted before this run began.
    """
    global _STOPPED
    if _STOPPED or (spec.sweep_id and spec.sweep_id in _CANCELLED_SWEEPS):
        return None
    from dnfomp_nlp.planning import plan, problem_from_scenario
    from formulations.problem import trajectory_cost

    name = spec.scenario.name
    t0 = time.perf_counter()
    trace: list[dict[str, Any]] = []
    blob = None
    try:
        with interrupt.noting():
            result = plan(spec.scenario, spec.method, spec.seed, n_poses=spec.n_poses, initial=spec.initial,
                          **spec.options)
            cost = trajectory_cost(result.trajectory.poses, problem_from_scenario(spec.scenario,
                                                                                  result.trajectory.n))
            record = records.run_record(result, name, cost=cost)
            if spec.solutions_dir is not None:
                record["commonroad"] = commonroad_verdict(result, spec)
            trace = [dict(row) for row in result.trace]
            if spec.keep_field and result.field is not None:
                blob = field_to_bytes(result.field)
    except KeyboardInterrupt:
        _STOPPED = _POOL_WORKER
        record = records.failed_record(name, spec.method, spec.seed,
                                       f"interrupted (Ctrl-C) after {time.perf_counter() - t0:.2f} s",
                                       status=records.INTERRUPTED_STATUS)
    except Exception as err:  # noqa: BLE001 - the harness records any failure of a method and goes on
        record = records.failed_record(name, spec.method, spec.seed, err)
    record["run_key"] = spec.key
    record["host"] = platform.node()
    return Outcome(spec.index, record, trace, blob, _dask_worker())


def commonroad_verdict(result: Any, spec: RunSpec) -> dict[str, Any]:
    """Write the run's CommonRoad solution file (``dnfomp_nlp.commonroad.write_solution``) and judge it
    with CommonRoad's own checker (``check_solution``): a JSON-able verdict with the file's name."""
    from dnfomp_nlp.commonroad import check_solution, write_solution

    path = spec.scenario.source.split("#")[0]
    try:
        file = write_solution(result, path, spec.solutions_dir, scenario=spec.scenario,
                              tag=f"{spec.method}_seed{spec.seed}",
                              computation_time=float(result.timings.get("total", 0.0)))
    except Exception as err:  # noqa: BLE001 - a plan that cannot become a solution file is recorded as such
        reason = f"{type(err).__name__}: {err}"
        return {"available": True, "accepted": False, "failed": ["export"], "reason": reason}
    verdict = check_solution(file, path)
    keep = ("available", "accepted", "failed", "reason", "infeasible_step")
    return {"solution_file": Path(file).name, **{k: verdict.get(k) for k in keep}}


def _dask_worker() -> str | None:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return None


def field_to_bytes(model: Any) -> bytes | None:
    """The field as bytes (``field.save_field``'s format for the per-plan field, ``field.network``'s for a
    reusable one such as the factored model's map field), or None when it cannot be saved."""
    from field import save_field
    from field.network import FieldNetwork, save_network

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "field.pt"
        try:
            (save_network if isinstance(model, FieldNetwork) else save_field)(model, path)
        except Exception:  # noqa: BLE001 - a figure is not worth failing a run for
            return None
        return path.read_bytes()


def field_from_bytes(blob: bytes) -> Any:
    """The field back from :func:`field_to_bytes`."""
    from field import load_field
    from field.map_field import MapField
    from field.network import load_network
    from field.pair import PairField

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "field.pt"
        path.write_bytes(blob)
        try:
            return load_field(path)
        except (ValueError, KeyError):
            return load_network(path, {"MapField": MapField, "PairField": PairField})[0]


def _mark(outcome: Outcome, jobs_on_host: int) -> Outcome:
    outcome.record["jobs_on_host"] = int(jobs_on_host)
    return outcome


#: record keys that depend on where and when a run ran, not on what it computed
WHERE_AND_WHEN = ("timings", "host", "jobs_on_host", "worker_host")


def record_differences(a: Sequence[dict[str, Any]], b: Sequence[dict[str, Any]]) -> list[str]:
    """What differs between two sweeps' records, matched by (scenario, method, seed), apart from
    :data:`WHERE_AND_WHEN`; an empty list when they agree (trajectories compared exactly)."""
    def keyed(recs):
        return {(r["scenario"], r["method"], r["seed"]): r for r in recs}

    ka, kb = keyed(a), keyed(b)
    out = [f"{k}: only in the first" for k in ka.keys() - kb.keys()]
    out += [f"{k}: only in the second" for k in kb.keys() - ka.keys()]
    for k in sorted(ka.keys() & kb.keys(), key=str):
        ra, rb = ka[k], kb[k]
        for name in sorted((ra.keys() | rb.keys()) - set(WHERE_AND_WHEN)):
            if ra.get(name) != rb.get(name):
                out.append(f"{k}: {name} differs")
    return out


# ----------------------------------------------------------------------------- in this process
def run_serial(specs: Sequence[RunSpec], sink: Sink) -> bool:
    """Every run in this process, in order; True when Ctrl-C stopped the sweep."""
    for spec in specs:
        outcome = execute(spec)
        sink(_mark(outcome, 1))
        if outcome.record["status"] == records.INTERRUPTED_STATUS:
            return True
    return False


# ----------------------------------------------------------------------------- worker processes
def _worker_init(threads: int) -> None:
    """Worker start: torch threads, and a SIGINT outside a run only stops the worker taking runs."""
    global _POOL_WORKER
    from field.threads import set_torch_threads

    _POOL_WORKER = True
    os.environ["OMP_NUM_THREADS"] = str(threads)
    set_torch_threads(threads)

    def stop(signum, frame):
        global _STOPPED
        _STOPPED = True
        interrupt.request()

    signal.signal(signal.SIGINT, stop)


def run_processes(specs: Sequence[RunSpec], sink: Sink, jobs: int, threads: int = 1) -> bool:
    """The runs on ``jobs`` spawned worker processes; True when Ctrl-C stopped the sweep."""
    if not specs:
        return False
    slots = min(jobs, len(specs))
    ctx = multiprocessing.get_context("spawn")
    pool = cf.ProcessPoolExecutor(max_workers=slots, mp_context=ctx, initializer=_worker_init,
                                  initargs=(threads,))
    futures: dict[cf.Future, RunSpec] = {}
    try:
        futures = {pool.submit(execute, spec): spec for spec in specs}
        for future in cf.as_completed(futures):
            _collect(future, futures[future], sink, slots)
        return False
    except KeyboardInterrupt:
        _stop_workers(pool, futures, sink, slots)
        return True
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _collect(future: cf.Future, spec: RunSpec, sink: Sink, slots: int) -> None:
    try:
        outcome = future.result()
    except cf.CancelledError:
        return
    except Exception as err:  # noqa: BLE001 - a worker that died: the run is recorded as failed
        outcome = Outcome(spec.index, records.failed_record(spec.scenario.name, spec.method, spec.seed, err))
        outcome.record["run_key"] = spec.key
    if outcome is not None:
        sink(_mark(outcome, slots))


def _stop_workers(pool: cf.ProcessPoolExecutor, futures: dict, sink: Sink, slots: int) -> None:
    """After Ctrl-C: cancel what has not started, forward SIGINT to the workers (a Ctrl-C typed in a
    terminal reached them already; a SIGINT sent to this process alone did not), and record what the
    runs in progress send back within the grace period; then end the workers."""
    for future in futures:
        future.cancel()
    children = multiprocessing.active_children()
    for child in children:
        try:
            os.kill(child.pid, signal.SIGINT)
        except (ProcessLookupError, TypeError):
            pass
    pending = [f for f in futures if not f.cancelled()]
    done, _ = cf.wait(pending, timeout=INTERRUPT_GRACE_S)
    for future in done:
        _collect(future, futures[future], sink, slots)
    for child in children:
        if child.is_alive():
            child.terminate()


# ----------------------------------------------------------------------------- Dask
def connect(address: str, timeout_s: float = 10.0):
    """A ``distributed.Client`` on the scheduler at ``address``; ValueError when it cannot be reached
    or dask.distributed is not installed (``pip install '.[cluster]'``)."""
    try:
        from distributed import Client
    except ImportError:
        raise ValueError("--dask needs dask.distributed: pip install '.[cluster]'") from None
    try:
        return Client(address, timeout=timeout_s)
    except (OSError, TimeoutError, ValueError) as err:
        raise ValueError(f"--dask {address}: cannot reach the Dask scheduler ({err})") from None


def _slots_by_worker(client, n_runs: int) -> dict[str, tuple[str, int]]:
    """worker address -> (host, job slots on that host)."""
    workers = client.scheduler_info().get("workers", {})
    per_host: dict[str, int] = {}
    for info in workers.values():
        per_host[info.get("host")] = per_host.get(info.get("host"), 0) + int(info.get("nthreads", 1))
    return {addr: (info.get("host"), min(per_host[info.get("host")], n_runs))
            for addr, info in workers.items()}


def run_dask(specs: Sequence[RunSpec], sink: Sink, client) -> bool:
    """The runs as tasks on the Dask cluster of ``client``; True when Ctrl-C stopped the sweep.

    Tasks run in worker threads, where no signal handler can be installed: after Ctrl-C the workers
    get an interrupt request, which stops an IPOPT, SQP or Adam solve at its next iteration.
    """
    from distributed import as_completed

    if not specs:
        return False
    futures = {client.submit(execute, spec, pure=False, key=f"dnfomp-run-{spec.sweep_id}-{spec.index}"): spec
               for spec in specs}
    slots = _slots_by_worker(client, len(specs))
    try:
        for future in as_completed(list(futures)):
            _dask_collect(future, futures[future], sink, client, slots, len(specs))
        return False
    except KeyboardInterrupt:
        # the workers drop this sweep's runs that have not started and stop the running ones, whose
        # "interrupted" records are awaited; the others come back as None at once
        running = [f for f in futures if not f.done()]
        for sweep_id in {spec.sweep_id for spec in specs}:
            client.run(cancel_sweep, sweep_id)
        try:
            for future in as_completed(running, timeout=INTERRUPT_GRACE_S):
                _dask_collect(future, futures[future], sink, client, slots, len(specs))
        except TimeoutError:
            pass
        client.cancel([f for f in futures if not f.done()])
        client.run(interrupt.clear)
        return True


def _dask_collect(future, spec: RunSpec, sink: Sink, client, slots: dict, n_runs: int) -> None:
    try:
        outcome = future.result()
    except Exception as err:  # noqa: BLE001 - a lost worker: the run is recorded as failed
        outcome = Outcome(spec.index, records.failed_record(spec.scenario.name, spec.method, spec.seed, err))
        outcome.record["run_key"] = spec.key
    if outcome is None:
        return
    if outcome.worker not in slots:
        slots.update(_slots_by_worker(client, n_runs))
    host, n = slots.get(outcome.worker, (None, 1))
    if host is not None:
        outcome.record["worker_host"] = host
    sink(_mark(outcome, n))
