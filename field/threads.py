"""The torch thread-count setting: one thread unless ``DNFOMP_TORCH_THREADS`` says otherwise.

:func:`apply_default_threads` (run by ``import field`` and ``import dnfomp_nlp``) sets torch's
intra-op thread count to :func:`default_torch_threads` once per process: at once when torch is
already imported, else right after torch is first imported (a one-shot import hook), so that
importing this project does not import torch. A later ``torch.set_num_threads`` or
:func:`set_torch_threads` by the user is left alone.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import os
import sys
import warnings

# One thread by default: with another process busy on the second core, one training step of the
# 3 x 128 network on a batch of 256 took 142 ms with torch's default 2 threads and 1.6 ms with 1
# (threads spin-waiting on a core that is not theirs). The fast CasADi export runs its float64
# matrix products through torch as well, so this setting also governs it.
DEFAULT_TORCH_THREADS = 1
#: environment variable overriding DEFAULT_TORCH_THREADS (a positive integer)
THREADS_ENV = "DNFOMP_TORCH_THREADS"

_applied = False


def default_torch_threads() -> int:
    """``DNFOMP_TORCH_THREADS`` when set (a positive integer, else ValueError naming it), else 1."""
    text = os.environ.get(THREADS_ENV, "").strip()
    if not text:
        return DEFAULT_TORCH_THREADS
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"{THREADS_ENV} must be a positive integer (torch threads), got {text!r}")
    return n


def set_torch_threads(n: int | None = None) -> None:
    """Set torch's intra-op thread count (process-wide, as torch itself is); n >= 1, None: the default."""
    import torch

    if n is None:
        n = default_torch_threads()
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"thread count must be a positive integer, got {n!r}")
    torch.set_num_threads(int(n))


def apply_default_threads() -> None:
    """Give torch the default thread count once per process, now or when torch gets imported."""
    global _applied
    if _applied:
        return
    _applied = True
    try:
        n = default_torch_threads()
    except ValueError as err:  # an import must not fail on it; whoever asks for the setting gets the error
        warnings.warn(f"{err}; using {DEFAULT_TORCH_THREADS}", stacklevel=2)
        n = DEFAULT_TORCH_THREADS
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)
    else:
        sys.meta_path.insert(0, _TorchHook(n))


class _TorchHook(importlib.abc.MetaPathFinder):
    """Finds nothing itself: wraps the loader of the top-level ``torch`` module so that its thread
    count is set as soon as it has loaded, then removes itself."""

    def __init__(self, threads: int):
        self.threads = threads

    def find_spec(self, name, path=None, target=None):
        if name != "torch":
            return None
        if self in sys.meta_path:
            sys.meta_path.remove(self)
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is None or spec.loader is None:
            return spec
        spec.loader = _SetThreadsAfter(spec.loader, self.threads)
        return spec


class _SetThreadsAfter(importlib.abc.Loader):
    def __init__(self, loader, threads: int):
        self.loader, self.threads = loader, threads

    def create_module(self, spec):
        return self.loader.create_module(spec)

    def exec_module(self, module):
        module.__spec__.loader = module.__loader__ = self.loader
        self.loader.exec_module(module)
        module.set_num_threads(self.threads)

    def __getattr__(self, name):
        return getattr(self.loader, name)
