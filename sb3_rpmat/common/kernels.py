"""Kernel choices: PyTorch's own CPU kernels for small tensors, the fused Adam step.

On a CPU, PyTorch routes some float operations (GELU among them) through oneDNN, whose per-call
set-up dominates at rollout sizes: a GELU of ``(8, 1, 64)`` takes 8.5 us through oneDNN and
1.3 us through PyTorch's own kernel on this project's 2-core machine
(``benchmarks/generation.py`` measures the effect on ``act``). :func:`native_kernels` turns oneDNN
off for a block of code and restores the previous setting after it; GPUs are unaffected.
:func:`adam_kwargs` gives the policies the fused Adam kernel.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch as th


@contextmanager
def native_kernels() -> Iterator[None]:
    """Context in which CPU operations use PyTorch's own kernels instead of oneDNN."""
    previous = th.backends.mkldnn.enabled
    th.backends.mkldnn.enabled = False  # type: ignore[assignment]
    try:
        yield
    finally:
        th.backends.mkldnn.enabled = previous  # type: ignore[assignment]


def adam_kwargs(optimizer_class: type[th.optim.Optimizer], optimizer_kwargs: dict | None) -> dict | None:
    """The policies' optimizer keywords: SB3's Adam default (``eps=1e-5``) with the fused kernel.

    One fused Adam step over the ~80 parameter tensors of an RPMAT policy takes 0.6 ms here
    against 2.5 ms for the per-tensor loop (same update rule). Keywords given by the user, or
    another optimizer class, are left alone.
    """
    if optimizer_kwargs is None and optimizer_class in (th.optim.Adam, th.optim.AdamW):
        return {"eps": 1e-5, "fused": True}
    return optimizer_kwargs
