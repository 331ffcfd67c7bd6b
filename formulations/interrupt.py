"""Ctrl-C that stops a solve: a process-wide "interrupt requested" flag and two SIGINT contexts.

Why: inside an IPOPT solve every Python callback (the iteration recorder, the field's fast export) runs
under CasADi, which catches a ``KeyboardInterrupt`` raised there, prints ``KeyboardInterruptException``
and carries on. So a solve must not rely on the exception: during the solve SIGINT only sets a flag,
the solver's own loop (IPOPT's iteration callback, the SQP and Adam loops) sees the flag and stops,
and the wrapper raises ``KeyboardInterrupt`` after the solver has returned.

- :func:`deferring`: SIGINT sets the flag and nothing else (a second SIGINT raises at once, for a
  solver that never looks at the flag); on leaving, ``KeyboardInterrupt`` is raised when the flag is
  set. Wrap native solver calls in it.
- :func:`noting`: SIGINT sets the flag *and* raises ``KeyboardInterrupt`` (Python's behaviour, plus a
  flag that survives a ``KeyboardInterrupt`` swallowed by CasADi while it builds a function); on
  leaving, ``KeyboardInterrupt`` is raised when the flag is set. Wrap a whole plan in it.
- :func:`requested`, :func:`request`, :func:`check`, :func:`clear`: the flag itself.

Both contexts install their handler only in the main thread (``signal`` allows nothing else) and
restore the previous handler on leaving; elsewhere they only check the flag on leaving, which
:func:`request` (e.g. from a task scheduler) can set from any thread. Any exception that leaves a
context while the flag is set becomes ``KeyboardInterrupt`` (chained to it). Raising
``KeyboardInterrupt`` because of the flag clears it, so that a later solve starts afresh.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

_flag = threading.Event()


def requested() -> bool:
    """Whether an interrupt was requested and not yet delivered as ``KeyboardInterrupt``."""
    return _flag.is_set()


def request() -> None:
    """Ask the running solve to stop at its next check (safe from any thread or a signal handler)."""
    _flag.set()


def clear() -> None:
    """Forget a pending request."""
    _flag.clear()


def check() -> None:
    """Raise ``KeyboardInterrupt`` (and clear the flag) when an interrupt was requested."""
    if _flag.is_set():
        _flag.clear()
        raise KeyboardInterrupt


def _deferring_handler(signum, frame) -> None:
    if _flag.is_set():  # the second Ctrl-C: the user does not want to wait for the solver's next check
        _flag.clear()
        raise KeyboardInterrupt
    _flag.set()


def _noting_handler(signum, frame) -> None:
    _flag.set()
    raise KeyboardInterrupt


@contextmanager
def _handling(handler) -> Iterator[None]:
    installed = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGINT) if installed else None
    if installed:
        signal.signal(signal.SIGINT, handler)
    try:
        yield
    except KeyboardInterrupt:
        _flag.clear()  # being delivered now
        raise
    except BaseException as err:
        if not _flag.is_set():
            raise
        # e.g. CasADi turning a swallowed KeyboardInterrupt into a RuntimeError: the cause was the user
        _flag.clear()
        raise KeyboardInterrupt from err
    finally:
        if installed:
            signal.signal(signal.SIGINT, previous if previous is not None else signal.default_int_handler)
    check()


def deferring():
    """Context: SIGINT only requests an interrupt; leaving raises ``KeyboardInterrupt`` if one was."""
    return _handling(_deferring_handler)


def noting():
    """Context: SIGINT requests an interrupt and raises ``KeyboardInterrupt``; leaving raises it if one
    was requested (a ``KeyboardInterrupt`` swallowed on the way, as CasADi does, still stops the run)."""
    return _handling(_noting_handler)


__all__ = ["check", "clear", "deferring", "noting", "request", "requested"]
