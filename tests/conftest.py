"""Shared fixtures: one torch thread, a tiny continuous multi-agent env, the algorithm list."""

from __future__ import annotations

from sb3_rpmat.common.notices import quiet_gym

quiet_gym()  # Stable-Baselines3 imports gym when it is installed (the football extra): first without its notice

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch as th  # noqa: E402
from gymnasium import spaces  # noqa: E402
from pettingzoo.utils.env import ParallelEnv  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402

import envs  # noqa: E402
from envs.joint import JointEnv  # noqa: E402
from sb3_rpmat.presets import ALGOS  # noqa: E402

#: every transformer preset (RPMAT, its ablations, MAT, PMAT)
TRANSFORMER_PRESETS = [name for name, spec in ALGOS.items() if spec.algo.endswith(":RPMAT")]


@pytest.fixture
def first_minibatch_measured(monkeypatch):
    """RPMAT computes ``first_minibatch_deviation`` in every ``train()`` (acting and training must agree)."""
    from sb3_rpmat.rpmat import RPMAT

    monkeypatch.setattr(RPMAT, "measure_first_minibatch", True)


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tiny networks on 2 shared cores: one thread is faster and deterministic."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


class ToyReach(ParallelEnv):
    """Three agents with different observation and action sizes and continuous actions.

    Agent ``i`` observes ``obs_sizes[i]`` uniform numbers and is rewarded for putting its first
    action dimension on its first observation: team reward ``-mean_i (a_i[0] - o_i[0])^2``.
    Episodes last ``episode_length`` steps (truncation).
    """

    metadata = {"name": "toy_reach_v0", "render_modes": []}

    def __init__(self, episode_length: int = 5, obs_sizes=(3, 4, 3), act_sizes=(1, 2, 2)) -> None:
        self.possible_agents = [f"agent_{i}" for i in range(len(obs_sizes))]
        box = lambda k: spaces.Box(-1.0, 1.0, (k,), np.float32)  # noqa: E731
        self.observation_spaces = {a: box(k) for a, k in zip(self.possible_agents, obs_sizes)}
        self.action_spaces = {a: box(k) for a, k in zip(self.possible_agents, act_sizes)}
        self.episode_length = episode_length
        self.rng = np.random.default_rng()
        self.agents: list[str] = []

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    def _observe(self) -> dict[str, np.ndarray]:
        shapes = {a: self.observation_spaces[a].shape for a in self.agents}
        self._obs = {a: self.rng.uniform(-1, 1, shape).astype(np.float32) for a, shape in shapes.items()}
        return self._obs

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self.t = 0
        return self._observe(), {a: {} for a in self.agents}

    def step(self, actions):
        reward = -float(np.mean([(actions[a][0] - self._obs[a][0]) ** 2 for a in self.agents]))
        self.t += 1
        done = self.t >= self.episode_length
        agents = list(self.agents)
        obs = self._observe()
        if done:
            self.agents = []
        return (
            obs,
            {a: reward for a in agents},
            {a: False for a in agents},
            {a: done for a in agents},
            {a: {} for a in agents},
        )


class StopAt(BaseCallback):
    """Stop the rollout at the ``calls``-th step (``on_step`` returns False there)."""

    def __init__(self, calls: int) -> None:
        super().__init__()
        self.calls = calls

    def _on_step(self) -> bool:
        return self.n_calls < self.calls


def make_toy_reach(**kwargs) -> JointEnv:
    return JointEnv(ToyReach(**kwargs))


def make_order_game(**kwargs) -> JointEnv:
    return envs.make_env("order_game", **{"n_agents": 3, "n_symbols": 3, "episode_length": 4, **kwargs})


#: (name, factory) of a discrete and a continuous (heterogeneous, padded) test env
TEST_ENVS = {"discrete": make_order_game, "continuous": make_toy_reach}
