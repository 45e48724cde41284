"""Rollout storage for RPMAT: per-agent values / log-probs / advantages and the sampled order.

Extends SB3's :class:`~stable_baselines3.common.buffers.DictRolloutBuffer` (same observation
storage and flattening) with the fields the order and the role encoder need:

* ``orders`` ``(T, E, n)`` and ``order_log_probs`` ``(T, E)``: the sampled Plackett-Luce order;
* ``agent_log_probs``, ``agent_values``, ``agent_rewards`` ``(T, E, n)``: per-agent PPO terms;
  per-agent GAE gives ``agent_advantages`` / ``agent_returns`` (MAT's "GAE per agent on the
  replicated team reward");
* ``role_noise`` ``(T, E, n, d)``: the Gumbel noise (or random roles) of the role sample;
* ``history_length`` ``(T, E)`` and ``history_prefix`` ``(E, H-1, n, obs_dim)``: the role encoder's
  observation window is rebuilt from the stored ``obs`` plus the ``H - 1`` observations that
  preceded the rollout, so no window is stored per step;
* ``role_state`` ``(T, E, n, hidden)`` when the role encoder carries its GRU state
  (``role_memory="recurrent"``): the state each step started from. Its windows are rebuilt from
  this rollout's steps only (``history_length`` is cut at the rollout's first step) and carry
  the states beside the observations, so training can rerun the GRU from the state stored before
  the window's first step.

Everything lives in preallocated numpy arrays; there are no per-step Python objects.
"""

from __future__ import annotations

from collections.abc import Generator
from typing import NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictRolloutBuffer
from stable_baselines3.common.type_aliases import TensorDict

from sb3_rpmat.common.spaces import space_shape


class RPMATRolloutSamples(NamedTuple):
    observations: TensorDict
    actions: th.Tensor  # (B, n) long or (B, n, A)
    old_agent_values: th.Tensor  # (B, n) denormalised
    old_agent_log_probs: th.Tensor  # (B, n)
    agent_advantages: th.Tensor  # (B, n)
    agent_returns: th.Tensor  # (B, n)
    orders: th.Tensor  # (B, n) long
    old_order_log_probs: th.Tensor  # (B,)
    role_noise: th.Tensor | None  # (B, n, d)
    history: th.Tensor | None  # (B, H, n, obs_dim), right-aligned; recurrent roles: (B, H, n, obs_dim + hidden)
    history_length: th.Tensor | None  # (B,)


class RPMATRolloutBuffer(DictRolloutBuffer):
    """Rollout buffer with per-agent PPO fields, the sampled order and the role-history window.

    :param history_len: role-encoder window ``H`` (0 when the policy has no role encoder)
    :param role_dim: per-agent size of the stored role noise (0 when there is none)
    :param role_state_dim: per-agent size of the stored role-encoder state (0: none, e.g. a window)
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        gae_lambda: float = 1.0,
        gamma: float = 0.99,
        n_envs: int = 1,
        history_len: int = 0,
        role_dim: int = 0,
        role_state_dim: int = 0,
    ) -> None:
        self.n_agents, self.agent_obs_dim = space_shape(observation_space["obs"])
        self.history_len = history_len
        self.role_dim = role_dim
        self.role_state_dim = role_state_dim
        self.discrete = isinstance(action_space, spaces.MultiDiscrete)
        super().__init__(buffer_size, observation_space, action_space, device, gae_lambda, gamma, n_envs)

    def reset(self) -> None:
        super().reset()
        shape = (self.buffer_size, self.n_envs, self.n_agents)
        self.agent_rewards = np.zeros(shape, dtype=np.float32)
        self.agent_values = np.zeros(shape, dtype=np.float32)
        self.agent_log_probs = np.zeros(shape, dtype=np.float32)
        self.agent_advantages = np.zeros(shape, dtype=np.float32)
        self.agent_returns = np.zeros(shape, dtype=np.float32)
        self.orders = np.zeros(shape, dtype=np.int64)
        self.order_log_probs = np.zeros(shape[:2], dtype=np.float32)
        self.role_noise = np.zeros((*shape, self.role_dim), dtype=np.float32) if self.role_dim else None
        self.history_length = np.zeros(shape[:2], dtype=np.int64)
        state_dim = self.role_state_dim
        self.role_state = np.zeros((*shape, state_dim), dtype=np.float32) if state_dim else None
        prefix_len = 0 if state_dim else max(self.history_len - 1, 0)  # carried states need no prefix
        self.history_prefix = np.zeros((self.n_envs, prefix_len, self.n_agents, self.agent_obs_dim), dtype=np.float32)

    def nbytes_per_step(self) -> float:
        """Bytes of storage per stored env step (all arrays, the window prefix amortised)."""
        arrays = [v for v in vars(self).values() if isinstance(v, np.ndarray)]
        arrays += list(self.observations.values())
        return sum(a.nbytes for a in arrays) / (self.buffer_size * self.n_envs)

    def set_history_prefix(self, prefix: np.ndarray) -> None:
        """The ``H - 1`` observations before the rollout's first step, ``(E, H-1, n, obs_dim)``."""
        self.history_prefix[...] = prefix

    def add(  # type: ignore[override]
        self,
        obs: dict[str, np.ndarray],
        action: np.ndarray,
        agent_rewards: np.ndarray,
        episode_start: np.ndarray,
        agent_values: th.Tensor,
        agent_log_probs: th.Tensor,
        order: th.Tensor,
        order_log_prob: th.Tensor,
        role_noise: th.Tensor | None,
        history_length: th.Tensor | None,
        role_state: th.Tensor | None = None,
        envs: slice | None = None,
    ) -> None:
        """Store one step of ``n_envs`` transitions (tensors are the policy's ActOutput fields).

        :param envs: store only these envs' part of the step (the arguments hold those envs
            only) and stay at this step; :meth:`end_step` moves on once every part is stored
        """
        pos, part = self.pos, slice(None) if envs is None else envs
        for key in self.observations:
            self.observations[key][pos, part] = np.asarray(obs[key]).reshape(self.observations[key][pos, part].shape)
        self.actions[pos, part] = np.asarray(action).reshape(self.actions[pos, part].shape)
        self.agent_rewards[pos, part] = agent_rewards
        self.episode_starts[pos, part] = episode_start
        self.agent_values[pos, part] = agent_values.cpu().numpy()
        self.agent_log_probs[pos, part] = agent_log_probs.cpu().numpy()
        self.orders[pos, part] = order.cpu().numpy()
        self.order_log_probs[pos, part] = order_log_prob.cpu().numpy()
        if self.role_noise is not None and role_noise is not None:
            self.role_noise[pos, part] = role_noise.cpu().numpy()
        if history_length is not None:
            self.history_length[pos, part] = history_length.cpu().numpy()
        if self.role_state is not None and role_state is not None:
            self.role_state[pos, part] = role_state.cpu().numpy()
        if envs is None:
            self.end_step()

    def end_step(self) -> None:
        """Move to the next step (after :meth:`add` stored every env's part of this one)."""
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True

    def compute_returns_and_advantage(self, last_values: th.Tensor, dones: np.ndarray) -> None:  # type: ignore[override]
        """GAE(lambda) for every agent on its (replicated, bootstrapped) reward.

        :param last_values: ``(E, n)`` values of the observation after the last step
        :param dones: ``(E,)`` whether that observation starts a new episode
        """
        last_gae = np.zeros((self.n_envs, self.n_agents), dtype=np.float32)
        next_values = last_values.cpu().numpy()
        next_non_terminal = 1.0 - dones.astype(np.float32)
        for step in reversed(range(self.buffer_size)):
            if step < self.buffer_size - 1:
                next_non_terminal = 1.0 - self.episode_starts[step + 1]
                next_values = self.agent_values[step + 1]
            nnt = np.asarray(next_non_terminal, dtype=np.float32)[:, None]
            delta = self.agent_rewards[step] + self.gamma * next_values * nnt - self.agent_values[step]
            last_gae = delta + self.gamma * self.gae_lambda * nnt * last_gae
            self.agent_advantages[step] = last_gae
        self.agent_returns = self.agent_advantages + self.agent_values
        # SB3's single-value fields, for logging and for code that reads them
        alive = self.observations["alive"]
        count = np.maximum(alive.sum(-1), 1.0)
        self.values = (self.agent_values * alive).sum(-1) / count
        self.returns = (self.agent_returns * alive).sum(-1) / count
        self.advantages = self.returns - self.values

    def normalize_advantages(self) -> None:
        """Normalise per-agent advantages over (time, env, alive agent), as MAT does."""
        alive = self.observations["alive"] > 0.5
        values = self.agent_advantages[alive]
        if values.size > 1:
            self.agent_advantages = (self.agent_advantages - values.mean()) / (values.std() + 1e-8)

    def get(self, batch_size: int | None = None) -> Generator[RPMATRolloutSamples, None, None]:  # type: ignore[override]
        assert self.full, "the rollout buffer must be full before sampling"
        indices = np.random.permutation(self.buffer_size * self.n_envs)
        if not self.generator_ready:
            # window source: for env e, [prefix_e ; obs[:, e]] laid out env-major
            if self.history_len:
                steps = np.swapaxes(self.observations["obs"], 0, 1)  # (E, T, n, d)
                prefix = self.history_prefix
                if self.role_state is not None:  # [obs ; state before the step]; the padding is never read
                    steps = np.concatenate([steps, np.swapaxes(self.role_state, 0, 1)], axis=-1)
                    prefix = np.zeros((self.n_envs, self.history_len - 1, *steps.shape[2:]), dtype=np.float32)
                self._window_source = np.concatenate([prefix, steps], axis=1).reshape(
                    -1, self.n_agents, steps.shape[-1]
                )
            for key, obs in self.observations.items():
                self.observations[key] = self.swap_and_flatten(obs)
            for name in ("actions", "agent_values", "agent_log_probs", "agent_advantages", "agent_returns",
                         "orders", "order_log_probs", "history_length", "role_noise", "role_state"):
                if getattr(self, name) is not None:
                    setattr(self, name, self.swap_and_flatten(getattr(self, name)))
            self.generator_ready = True
        if batch_size is None:
            batch_size = self.buffer_size * self.n_envs
        for start in range(0, self.buffer_size * self.n_envs, batch_size):
            yield self._get_samples(indices[start : start + batch_size])

    def _history_windows(self, batch_inds: np.ndarray) -> np.ndarray:
        # flat index i = e * T + t (swap_and_flatten); the window ending at step t of env e is
        # rows [t, t + H) of env e's [prefix ; obs] block, which has T + H - 1 rows.
        env, step = np.divmod(batch_inds, self.buffer_size)
        first = env * (self.buffer_size + self.history_len - 1) + step
        rows = first[:, None] + np.arange(self.history_len)[None, :]
        return self._window_source[rows]  # (B, H, n, d) (d + hidden with carried role states)

    def _get_samples(self, batch_inds: np.ndarray, env=None) -> RPMATRolloutSamples:  # type: ignore[override]
        actions = self.actions[batch_inds].reshape(len(batch_inds), self.n_agents, -1)
        actions_t = self.to_torch(actions)
        actions_t = actions_t.squeeze(-1).long() if self.discrete else actions_t
        history = history_length = None
        if self.history_len:
            history = self.to_torch(self._history_windows(batch_inds))
            length = self.history_length[batch_inds].reshape(-1)
            if self.role_state is not None:  # the carried state is exact from the rollout's first step on
                length = np.minimum(length, batch_inds % self.buffer_size + 1)
            history_length = th.as_tensor(length, device=self.device)
        return RPMATRolloutSamples(
            observations={key: self.to_torch(obs[batch_inds]) for key, obs in self.observations.items()},
            actions=actions_t,
            old_agent_values=self.to_torch(self.agent_values[batch_inds]),
            old_agent_log_probs=self.to_torch(self.agent_log_probs[batch_inds]),
            agent_advantages=self.to_torch(self.agent_advantages[batch_inds]),
            agent_returns=self.to_torch(self.agent_returns[batch_inds]),
            orders=th.as_tensor(self.orders[batch_inds], device=self.device),
            old_order_log_probs=self.to_torch(self.order_log_probs[batch_inds].reshape(-1)),
            role_noise=None if self.role_noise is None else self.to_torch(self.role_noise[batch_inds]),
            history=history,
            history_length=history_length,
        )
