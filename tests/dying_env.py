"""A toy team whose agents die in mid-episode, and helpers to collect one RPMAT rollout without training.

:class:`DyingTeam` is a PettingZoo ``ParallelEnv``: agent ``i`` takes part in the first
``lifetimes[i]`` steps of every episode, then terminates and leaves ``agents``. The episode
ends after ``max(lifetimes)`` steps, when the last agents leave: by truncation (a time limit),
by termination, or alternately (``ending="alternate"``: even episodes truncate, odd ones
terminate), so one rollout holds both kinds of episode end. Observations are uniform noise;
the team reward is the share of agents that played action 1 (discrete) or ``-mean (a_0 - o_0)^2``
(continuous). The env checks that it is only ever sent the actions of the agents still in.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv
from stable_baselines3.common.callbacks import BaseCallback

from envs.joint import JointEnv
from sb3_rpmat import RPMAT
from sb3_rpmat.buffers import RPMATRolloutBuffer

ENDINGS = ("truncation", "termination", "alternate")


class DyingTeam(ParallelEnv):
    """Agents that leave the episode one by one (see the module docstring).

    :param lifetimes: steps each agent takes part in, per episode
    :param discrete: ``Discrete(n_actions)`` actions, else ``Box(-1, 1, (2,))``
    :param n_actions: discrete action count
    :param noop_action: the action index a dead agent is restricted to (read by ``JointEnv``)
    :param ending: how the episode ends, one of :data:`ENDINGS`
    :param obs_dim: local observation size
    """

    metadata = {"name": "dying_team_v0", "render_modes": []}

    def __init__(self, lifetimes=(4, 2, 1), discrete: bool = True, n_actions: int = 3, noop_action: int = 2,
                 ending: str = "alternate", obs_dim: int = 3) -> None:
        if ending not in ENDINGS:
            raise ValueError(f"ending must be one of {ENDINGS}, got {ending!r}")
        self.possible_agents = [f"agent_{i}" for i in range(len(lifetimes))]
        self.lifetimes = dict(zip(self.possible_agents, lifetimes))
        self.episode_length = max(lifetimes)
        self.discrete = discrete
        self.noop_action = noop_action
        self.ending = ending
        obs_box = spaces.Box(-1.0, 1.0, (obs_dim,), np.float32)
        act = spaces.Discrete(n_actions) if discrete else spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_spaces = {a: obs_box for a in self.possible_agents}
        self.action_spaces = {a: act for a in self.possible_agents}
        self.rng = np.random.default_rng()
        self.agents: list[str] = []
        self.episode = -1  # episodes started so far, minus one

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def _observe(self) -> dict[str, np.ndarray]:
        self._obs = {a: self.rng.uniform(-1, 1, self.observation_spaces[a].shape).astype(np.float32)
                     for a in self.agents}
        return self._obs

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self.t = 0
        self.episode += 1
        return self._observe(), {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]):
        if set(actions) != set(self.agents):
            raise AssertionError(f"step {self.t}: actions for {sorted(actions)}, agents in: {self.agents}")
        if self.discrete:
            reward = float(np.mean([int(actions[a]) == 1 for a in self.agents]))
        else:
            reward = -float(np.mean([(actions[a][0] - self._obs[a][0]) ** 2 for a in self.agents]))
        self.t += 1
        agents = list(self.agents)
        leaving = {a: self.t >= self.lifetimes[a] for a in agents}
        last = self.t >= self.episode_length
        by_time_limit = self.ending == "truncation" or (self.ending == "alternate" and self.episode % 2 == 0)
        terminations = {a: leaving[a] and not (last and by_time_limit) for a in agents}
        truncations = {a: last and by_time_limit for a in agents}
        self.agents = [a for a in agents if not leaving[a]]
        obs = self._observe()
        obs.update({a: np.zeros(self.observation_spaces[a].shape, np.float32) for a in agents if leaving[a]})
        return obs, {a: reward for a in agents}, terminations, truncations, {a: {} for a in agents}


def make_dying_team(**kwargs) -> JointEnv:
    return JointEnv(DyingTeam(**kwargs))


def alive_schedule(lifetimes=(4, 2, 1)) -> np.ndarray:
    """``alive[s, i]``: whether agent ``i`` takes part in step ``s`` of an episode, ``(max(lifetimes), n)``."""
    steps = np.arange(max(lifetimes))[:, None]
    return (steps < np.asarray(lifetimes)[None, :]).astype(np.float32)


class StepRecorder(BaseCallback):
    """Keeps what the env returned at each rollout step: team rewards, dones and infos."""

    def __init__(self) -> None:
        super().__init__()
        self.rewards: list[np.ndarray] = []
        self.dones: list[np.ndarray] = []
        self.infos: list[list[dict[str, Any]]] = []

    def _on_step(self) -> bool:
        self.rewards.append(np.array(self.locals["rewards"], dtype=np.float64))
        self.dones.append(np.array(self.locals["dones"], dtype=bool))
        self.infos.append([dict(info) for info in self.locals["infos"]])
        return True


def collect_rollout(model: RPMAT, recorder: BaseCallback | None = None) -> RPMATRolloutBuffer:
    """Fill ``model``'s rollout buffer with one rollout (advantages computed), without training.

    The buffer's arrays keep their ``(n_steps, n_envs, ...)`` layout until ``get()`` is called,
    and the policy is the one that acted.
    """
    _, callback = model._setup_learn(model.n_steps * model.n_envs, recorder)
    callback.on_training_start(locals(), globals())
    assert model.env is not None
    assert model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
    return model.rollout_buffer
