"""sb3-rpmat: the Role-Guided Prioritized Multi-Agent Transformer for Stable-Baselines3.

``import sb3_rpmat`` loads the algorithm (:class:`RPMAT`, its policy, the MAPPO / IPPO policies,
Plackett-Luce, the presets' names) and nothing of the workflow: the names of
:mod:`sb3_rpmat.experiment` offered here (:func:`make_model`, :func:`load_hyperparams`) import it
on first use, and the env registry (the top-level ``envs`` package) is imported only by what
builds an env.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from sb3_rpmat import _quiet  # noqa: F401  (first: drops gym's import-time notice, sb3_rpmat/common/notices.py)
from sb3_rpmat.common.batched_subproc import BatchedSubprocVecEnv, batched_layout
from sb3_rpmat.mappo import IPPOPolicy, MAPPOPolicy
from sb3_rpmat.plackett_luce import PlackettLuce
from sb3_rpmat.policies import RPMATPolicy
from sb3_rpmat.presets import ALGOS, AlgoSpec, get_spec
from sb3_rpmat.rpmat import RPMAT

__version__ = "0.1.0"

if TYPE_CHECKING:  # what the names below resolve to, for type checkers
    from sb3_rpmat.experiment.hyperparams import load_hyperparams, make_model

#: names of the workflow offered at the top level, each imported from its module on first use
_LAZY = {
    "load_hyperparams": "sb3_rpmat.experiment.hyperparams",
    "make_model": "sb3_rpmat.experiment.hyperparams",
}

__all__ = [
    "ALGOS", "RPMAT", "AlgoSpec", "BatchedSubprocVecEnv", "IPPOPolicy", "MAPPOPolicy", "PlackettLuce",
    "RPMATPolicy", "__version__", "batched_layout", "get_spec", "load_hyperparams", "make_model",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value  # once: later lookups do not come here
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
