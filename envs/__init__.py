"""Environments for sb3-rpmat: a registry of named PettingZoo tasks seen as joint Gymnasium envs.

>>> import envs
>>> env = envs.make_env("order_game", n_agents=2)
>>> obs, info = env.reset(seed=0)
>>> sorted(obs)
['action_mask', 'alive', 'obs', 'state']
"""

from envs.joint import JointEnv
from envs.registry import (
    DEFAULT_ENV,
    EnvBuildError,
    MissingExtraError,
    UnknownEnvError,
    get_entry,
    list_envs,
    make_env,
    register_env,
)

__all__ = [
    "DEFAULT_ENV",
    "EnvBuildError",
    "JointEnv",
    "MissingExtraError",
    "UnknownEnvError",
    "get_entry",
    "list_envs",
    "make_env",
    "register_env",
]
