"""Multi-agent particle environments (the ``mpe2`` package) factories."""

from __future__ import annotations

import inspect
from typing import Any


def make_spread(**kwargs: Any) -> Any:
    """``mpe2`` ``simple_spread_v3`` as a parallel env: 3 agents, discrete actions by default.

    :param kwargs: passed to ``simple_spread_v3.parallel_env`` (``N``, ``local_ratio``,
        ``max_cycles``, ``continuous_actions``, ``render_mode``, ...); unknown names raise
        ``TypeError`` listing the accepted ones. Defaults here: ``N=3``,
        ``continuous_actions=False``. Rewards differ between agents unless ``local_ratio=0``.
    :return: a PettingZoo ``ParallelEnv`` with ``state()`` (all agents' observations)
    """
    from mpe2 import simple_spread_v3
    from mpe2.simple_spread.simple_spread import raw_env

    accepted = sorted(p for p in inspect.signature(raw_env.__init__).parameters if p != "self")
    bad = sorted(set(kwargs) - set(accepted))
    if bad:
        raise TypeError(f"spread: unexpected keyword argument(s) {bad}; accepted: {accepted}")
    kwargs.setdefault("N", 3)
    kwargs.setdefault("continuous_actions", False)
    return simple_spread_v3.parallel_env(**kwargs)
