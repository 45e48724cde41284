"""Multi-agent particle environments (the ``mpe2`` package) factories."""

from __future__ import annotations

import importlib
import inspect
from typing import Any

# mpe2 1.2 renamed simple_spread_v3 to simple_spread_v4; 1.0-1.1 only have v3. Newest first.
SPREAD_VERSIONS = ("simple_spread_v4", "simple_spread_v3")


def spread_module() -> Any:
    """The newest ``simple_spread_v*`` module the installed ``mpe2`` has.

    Episode ends are the same in v3 and v4 with the defaults used here: v4 differs only when
    ``terminate_on_success=True`` and the team succeeds on the last cycle, which v4 reports as a
    termination (no value bootstrap: the episode really ended) and v3 as a truncation.

    :raises ImportError: ``mpe2`` is missing, or has none of :data:`SPREAD_VERSIONS` (names the
        installed version)
    """
    mpe2 = importlib.import_module("mpe2")
    for name in SPREAD_VERSIONS:
        try:
            return importlib.import_module(f"mpe2.{name}")
        except ModuleNotFoundError:
            continue
    version = getattr(mpe2, "__version__", "?")
    raise ImportError(
        f"mpe2 {version} has none of {', '.join(SPREAD_VERSIONS)}; the project is tested with mpe2 1.1-1.2"
    )


def make_spread(**kwargs: Any) -> Any:
    """``mpe2`` simple spread (v4, or v3 on mpe2 < 1.2) as a parallel env: 3 agents, discrete actions.

    :param kwargs: passed to ``simple_spread_v*.parallel_env`` (``N``, ``local_ratio``,
        ``max_cycles``, ``continuous_actions``, ``render_mode``, ...); unknown names raise
        ``TypeError`` listing the accepted ones. Defaults here: ``N=3``,
        ``continuous_actions=False``. Rewards differ between agents unless ``local_ratio=0``.
    :return: a PettingZoo ``ParallelEnv`` with ``state()`` (all agents' observations)
    """
    module = spread_module()
    from mpe2.simple_spread.simple_spread import raw_env

    accepted = sorted(p for p in inspect.signature(raw_env.__init__).parameters if p != "self")
    bad = sorted(set(kwargs) - set(accepted))
    if bad:
        raise TypeError(f"spread: unexpected keyword argument(s) {bad}; accepted: {accepted}")
    kwargs.setdefault("N", 3)
    kwargs.setdefault("continuous_actions", False)
    return module.parallel_env(**kwargs)
