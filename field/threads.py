"""The torch thread-count setting of the field package."""

from __future__ import annotations

import torch

# One thread by default: with another process busy on the second core, one training step of the
# 3 x 128 network on a batch of 256 took 142 ms with torch's default 2 threads and 1.6 ms with 1
# (threads spin-waiting on a core that is not theirs). The fast CasADi export runs its float64
# matrix products through torch as well, so this setting also governs it.
DEFAULT_TORCH_THREADS = 1


def set_torch_threads(n: int = DEFAULT_TORCH_THREADS) -> None:
    """Set torch's intra-op thread count (process-wide, as torch itself is); n >= 1."""
    if int(n) != n or n < 1:
        raise ValueError(f"thread count must be a positive integer, got {n!r}")
    torch.set_num_threads(int(n))
