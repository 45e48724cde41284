"""A PettingZoo ``ParallelEnv`` seen as one joint Gymnasium environment.

A multi-agent transformer acts for the whole team at once, so the learner wants one
environment whose observation holds every agent's observation and whose action holds every
agent's action. :class:`JointEnv` does that conversion directly on the parallel API (no AEC
round trip), with arrays laid out once at construction:

* ``obs`` ``(n_agents, obs_dim)``: each agent's flattened local observation, zero-padded to the
  largest agent's size, followed by a one-hot agent id (``obs_dim = max_local + n_agents``);
* ``state`` ``(state_dim,)``: ``par_env.state()`` when the env has one, else the padded local
  observations (without ids) concatenated;
* ``alive`` ``(n_agents,)``: 1 while the agent takes part in the episode;
* ``action_mask`` ``(n_agents, A)``: discrete: the available actions, only the no-op for an
  agent that has left; continuous: 1 on each agent's real action dimensions, 0 on padding.

Actions are ``MultiDiscrete([A] * n_agents)`` (discrete) or ``Box(n_agents, act_dim)``
(continuous), where ``A``/``act_dim`` is the largest agent's size.

Episode rules:

* An agent that leaves before the end (terminated or truncated on its own) gets a zero local
  observation (its one-hot id stays), ``alive = 0`` and, when discrete, only its no-op; its
  action is not sent to the env any more and its reward counts as 0 in ``agent_rewards``.
* The joint episode ends when ``par_env.agents`` is empty. At that last step the agents that
  were still in keep their final observation and ``alive = 1`` (so a truncated episode can be
  bootstrapped from it). ``terminated`` is True when any of them ended by termination, else
  ``truncated`` is True (time limit); they are never both True.
* ``state``: ``par_env.state()`` is used when the env has a Box ``state_space`` or a
  ``state()`` that answers before the first reset; otherwise the padded observations.
* ``info``: the keys of the agents' infos (env-level facts such as ``leader``, ``won``,
  ``score``, MaMuJoCo's ``x_position``), the first live agent's value winning when they
  differ, without ``action_mask``; plus ``agent_rewards`` ``(n_agents,)``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any, SupportsFloat

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv

TEAM_REWARDS = ("mean", "sum")
INVALID_ACTIONS = ("noop", "raise")
_INFO_SKIP = frozenset({"action_mask"})


def _local_space(space: spaces.Space) -> tuple[spaces.Space, bool]:
    """Split a PettingZoo observation space into (observation part, carries an action mask)."""
    if isinstance(space, spaces.Dict) and "observation" in space.spaces and "action_mask" in space.spaces:
        return space.spaces["observation"], True
    return space, False


class JointEnv(gymnasium.Env):
    """Joint (team) Gymnasium view of a PettingZoo parallel environment.

    :param par_env: the PettingZoo ``ParallelEnv`` to wrap. Every agent's action space must be
        ``Discrete`` (then all of them) or a 1-D ``Box`` (then all of them).
    :param team_reward: ``"mean"`` or ``"sum"`` of the rewards of the agents that took part in
        the step. When those rewards are all identical (a shared team reward, as in MaMuJoCo,
        MPE with ``local_ratio=0`` or the order game) the shared value is returned in both
        modes: ``"sum"`` never multiplies a shared reward by the number of agents.
    :param check_finite: raise ``ValueError`` (naming the agent and the episode step) when an
        observation, the state or a reward holds NaN or inf.
    :param noop_action: the action index (``0 .. A-1``) a dead agent is restricted to, one int
        for all agents or one per agent. ``None`` reads ``par_env.noop_action`` (default 0).
    :param invalid_action: what to do with a discrete action that is inside ``[0, A)`` but
        outside the agent's own ``Discrete(n_i)`` (possible when agents have different action
        counts): ``"noop"`` sends the agent's no-op instead, ``"raise"`` raises ``ValueError``.
        Actions outside ``[0, A)`` always raise.
    :param standardize_obs: z-score each agent's local observation by its own mean and standard
        deviation at every step, as the official MAT's MA-MuJoCo wrapper does (MAT includes the
        agent id in the statistics; here the real local entries only, so the padding stays 0 and
        the id stays one-hot for RPMAT-Fix). The state is built from the raw observations.
    """

    def __init__(
        self,
        par_env: Any,
        team_reward: str = "mean",
        check_finite: bool = True,
        noop_action: int | Sequence[int] | None = None,
        invalid_action: str = "noop",
        standardize_obs: bool = False,
    ) -> None:
        if hasattr(par_env, "agent_iter") and hasattr(par_env, "last"):
            raise TypeError(
                f"JointEnv needs a PettingZoo ParallelEnv, got the AEC env {type(par_env).__name__}; "
                "convert it with pettingzoo.utils.conversions.aec_to_parallel(env)."
            )
        for attr in ("possible_agents", "reset", "step", "observation_space", "action_space"):
            if not hasattr(par_env, attr):
                raise TypeError(f"JointEnv needs a PettingZoo ParallelEnv; {type(par_env).__name__} has no `{attr}`.")
        self.par_env = par_env
        self.agents: list[str] = list(par_env.possible_agents)
        self.n_agents = n = len(self.agents)
        if n == 0:
            raise ValueError("JointEnv: the environment has no possible_agents.")
        self._index = {a: i for i, a in enumerate(self.agents)}
        self._configure(team_reward, check_finite, invalid_action, standardize_obs)

        # ---- observations: flatten, pad, one-hot id
        self._obs_spaces: list[spaces.Space] = []
        self._has_mask_obs: list[bool] = []
        self._obs_is_box: list[bool] = []
        for a in self.agents:
            local, has_mask = _local_space(par_env.observation_space(a))
            self._obs_spaces.append(local)
            self._has_mask_obs.append(has_mask)
            self._obs_is_box.append(isinstance(local, spaces.Box))
        self.obs_dims = [int(spaces.flatdim(s)) for s in self._obs_spaces]
        self.max_local = max(self.obs_dims)
        self.obs_dim = self.max_local + n
        self._obs_template = np.zeros((n, self.obs_dim), dtype=np.float32)
        self._obs_template[np.arange(n), self.max_local + np.arange(n)] = 1.0
        # Fast path (every agent present, 1-D Box observations, no mask in them): concatenate
        # all observations once and scatter them into the flattened (n, obs_dim) array.
        self._fast_obs = not any(self._has_mask_obs) and all(
            isinstance(s, spaces.Box) and len(s.shape) == 1 for s in self._obs_spaces
        )
        self._flat_dest = np.concatenate([i * self.obs_dim + np.arange(d) for i, d in enumerate(self.obs_dims)]).astype(
            np.intp
        )

        # ---- actions
        act_spaces = [par_env.action_space(a) for a in self.agents]
        if all(isinstance(s, spaces.Discrete) for s in act_spaces):
            self.discrete = True
            self.act_dims = [int(s.n) for s in act_spaces]
            self._act_starts = [int(s.start) for s in act_spaces]
            self.n_actions = max(self.act_dims)
            self.action_space: spaces.Space = spaces.MultiDiscrete([self.n_actions] * n)
            self._mask_template = np.zeros((n, self.n_actions), dtype=np.float32)
            for i, d in enumerate(self.act_dims):
                self._mask_template[i, :d] = 1.0
        elif all(isinstance(s, spaces.Box) and len(s.shape) == 1 for s in act_spaces):
            self.discrete = False
            self.act_dims = [int(s.shape[0]) for s in act_spaces]
            self.n_actions = max(self.act_dims)
            low = -np.ones((n, self.n_actions), dtype=np.float32)
            high = np.ones((n, self.n_actions), dtype=np.float32)
            self._act_cast: list[Any] = []
            for i, s in enumerate(act_spaces):
                low[i, : self.act_dims[i]] = s.low
                high[i, : self.act_dims[i]] = s.high
                self._act_cast.append(None if s.dtype == np.float32 else s.dtype)
            self.action_space = spaces.Box(low, high, dtype=np.float32)
            self._mask_template = np.zeros((n, self.n_actions), dtype=np.float32)
            for i, d in enumerate(self.act_dims):
                self._mask_template[i, :d] = 1.0
        else:
            kinds = sorted({type(s).__name__ for s in act_spaces})
            raise ValueError(
                f"JointEnv supports all-Discrete or all-1-D-Box action spaces; got {kinds} "
                f"({dict(zip(self.agents, act_spaces))})."
            )
        self.noop_action = getattr(par_env, "noop_action", 0) if noop_action is None else noop_action

        # ---- state
        self._state_mode, state_dim = self._find_state()
        self.state_dim = state_dim

        self.observation_space = spaces.Dict(
            {
                "obs": spaces.Box(-np.inf, np.inf, (n, self.obs_dim), dtype=np.float32),
                "state": spaces.Box(-np.inf, np.inf, (state_dim,), dtype=np.float32),
                "alive": spaces.Box(0.0, 1.0, (n,), dtype=np.float32),
                "action_mask": spaces.Box(0.0, 1.0, (n, self.n_actions), dtype=np.float32),
            }
        )
        meta = dict(getattr(par_env, "metadata", {}) or {})
        self.metadata = {"render_modes": list(meta.get("render_modes", []))}
        if "render_fps" in meta:
            self.metadata["render_fps"] = meta["render_fps"]
        self.render_mode = getattr(par_env, "render_mode", None)

        self._alive = np.zeros(n, dtype=np.float32)
        self._t = 0
        self._needs_reset = True

    # ------------------------------------------------------------------ configuration
    def _configure(
        self, team_reward: str, check_finite: bool, invalid_action: str = "noop", standardize_obs: bool = False
    ) -> None:
        if team_reward not in TEAM_REWARDS:
            raise ValueError(f"team_reward must be one of {TEAM_REWARDS}, got {team_reward!r}.")
        if invalid_action not in INVALID_ACTIONS:
            raise ValueError(f"invalid_action must be one of {INVALID_ACTIONS}, got {invalid_action!r}.")
        self.team_reward = team_reward
        self.check_finite = bool(check_finite)
        self.invalid_action = invalid_action
        self.standardize_obs = bool(standardize_obs)

    @property
    def noop_action(self) -> int | list[int]:
        """The action index a dead agent is restricted to (one int, or one per agent)."""
        return self._noop_action

    @noop_action.setter
    def noop_action(self, value: int | Sequence[int]) -> None:
        scalar = isinstance(value, (int, np.integer))
        per_agent = [int(value)] * self.n_agents if isinstance(value, (int, np.integer)) else [int(v) for v in value]
        if len(per_agent) != self.n_agents:
            raise ValueError(f"noop_action needs one entry per agent ({self.n_agents}), got {len(per_agent)}.")
        if self.discrete:
            for a, v, d in zip(self.agents, per_agent, self.act_dims):
                if not 0 <= v < d:
                    raise ValueError(f"noop_action {v} for agent {a!r} is outside its Discrete({d}).")
        self._noop_action = per_agent[0] if scalar else per_agent
        self._noops = per_agent
        # The action-mask row of an agent that has left the episode.
        self._dead_mask = np.zeros((self.n_agents, self.n_actions), dtype=np.float32)
        if self.discrete:
            self._dead_mask[np.arange(self.n_agents), per_agent] = 1.0
        else:
            self._dead_mask[:] = self._mask_template

    def _find_state(self) -> tuple[str, int]:
        """Decide where the state comes from: ``state_space``, a probed ``state()`` or the obs."""
        par = self.par_env
        space = getattr(par, "state_space", None)
        if isinstance(space, spaces.Box):
            return "env", int(np.prod(space.shape))
        state_fn = getattr(type(par), "state", None)
        if state_fn is not None and state_fn is not ParallelEnv.state:
            try:
                probe = np.asarray(par.state())
            except Exception:  # the env cannot give a state before reset: fall back
                probe = None
            if probe is not None and probe.size > 0:
                return "env", int(probe.size)
        return "obs", self.n_agents * self.max_local

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Reset the wrapped env (seeding it and its action spaces when ``seed`` is given)."""
        super().reset(seed=seed)
        obs_d, info_d = self.par_env.reset(seed=seed, options=options)
        if seed is not None:
            for i, a in enumerate(self.agents):
                self.par_env.action_space(a).seed(seed + i)
            self.action_space.seed(seed)
        self._t = 0
        self._alive[:] = 0.0
        live = list(self.par_env.agents)
        for a in live:
            self._alive[self._index[a]] = 1.0
        self._needs_reset = not live
        obs = self._build_obs(obs_d, info_d or {}, live)
        return obs, self._merge_info(info_d or {}, live)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], SupportsFloat, bool, bool, dict[str, Any]]:
        """Step every live agent with its slice of the joint ``action``."""
        if self._needs_reset:
            raise RuntimeError("JointEnv.step() called before reset() or after the episode ended; call reset().")
        par = self.par_env
        live = list(par.agents)
        env_actions = self._to_env_actions(action, live)
        obs_d, rew_d, term_d, trunc_d, info_d = par.step(env_actions)
        self._t += 1

        remaining = par.agents
        ended = len(remaining) == 0
        # Agents still in the episode; at its last step those who were there keep their final
        # observation (needed to bootstrap a truncated episode).
        present = live if ended else remaining
        everyone = live == self.agents
        if len(present) == self.n_agents:
            self._alive[:] = 1.0
        else:
            self._alive[:] = 0.0
            for a in present:
                self._alive[self._index[a]] = 1.0

        vals = [float(rew_d.get(a, 0.0)) for a in live]
        if everyone:
            agent_rewards = np.array(vals, dtype=np.float64)  # live == self.agents, in order
        else:
            agent_rewards = np.zeros(self.n_agents, dtype=np.float64)
            agent_rewards[[self._index[a] for a in live]] = vals
        if self.check_finite and not all(map(math.isfinite, vals)):
            bad = next(a for a, v in zip(live, vals) if not math.isfinite(v))
            raise ValueError(f"JointEnv: reward of agent {bad!r} is not finite at episode step {self._t}.")
        if not vals:
            reward = 0.0
        elif vals.count(vals[0]) == len(vals):  # shared team reward: the same in both modes
            reward = vals[0]
        elif self.team_reward == "mean":
            reward = math.fsum(vals) / len(vals)
        else:
            reward = math.fsum(vals)

        terminated = truncated = False
        if ended:
            self._needs_reset = True
            terminated = any(bool(term_d.get(a, False)) for a in live)
            truncated = not terminated

        obs = self._build_obs(obs_d, info_d, present)
        info = self._merge_info(info_d, live)
        info["agent_rewards"] = agent_rewards
        return obs, reward, terminated, truncated, info

    def render(self) -> Any:
        """Forward to the wrapped env's ``render()`` (MuJoCo: ``MUJOCO_GL=egl`` for headless)."""
        return self.par_env.render()

    def close(self) -> None:
        """Close the wrapped env."""
        self.par_env.close()

    # ------------------------------------------------------------------ helpers
    def _to_env_actions(self, action: Any, live: list[str]) -> dict[str, Any]:
        n, idx = self.n_agents, self._index
        if self.discrete:
            act = np.asarray(action).reshape(-1)
            if act.shape[0] != n:
                raise ValueError(f"JointEnv: expected {n} discrete actions, got shape {np.shape(action)}.")
            out: dict[str, Any] = {}
            for a in live:
                i = idx[a]
                j = int(act[i])
                if j >= self.act_dims[i] or j < 0:
                    if not 0 <= j < self.n_actions:
                        raise ValueError(f"JointEnv: action {j} of agent {a!r} is outside [0, {self.n_actions}).")
                    if self.invalid_action == "raise":
                        raise ValueError(
                            f"JointEnv: action {j} of agent {a!r} is outside its Discrete({self.act_dims[i]})."
                        )
                    j = self._noops[i]
                out[a] = self._act_starts[i] + j
            return out
        cont: np.ndarray = np.asarray(action, dtype=np.float32)
        if cont.shape != (n, self.n_actions):
            if cont.size != n * self.n_actions:
                raise ValueError(f"JointEnv: expected actions of shape {(n, self.n_actions)}, got {np.shape(action)}.")
            cont = cont.reshape(n, self.n_actions)
        out = {}
        for a in live:
            i = idx[a]
            cast = self._act_cast[i]
            row = cont[i, : self.act_dims[i]]
            out[a] = row if cast is None else row.astype(cast)
        return out

    def _build_obs(
        self, obs_d: dict[str, Any], info_d: dict[str, Any], present: Sequence[str]
    ) -> dict[str, np.ndarray]:
        obs = self._obs_template.copy()
        if self._fast_obs and len(present) == self.n_agents and len(obs_d) == self.n_agents:
            obs.reshape(-1)[self._flat_dest] = np.concatenate([obs_d[a] for a in self.agents])
            mask = self._mask_template.copy()
            if self.discrete and info_d:
                for a in present:
                    am = info_d.get(a, {}).get("action_mask")
                    if am is not None:
                        i = self._index[a]
                        mask[i, : self.act_dims[i]] = am
            return self._finish(obs, mask)
        mask = self._dead_mask.copy()
        idx, dims = self._index, self.obs_dims
        for a in present:
            i = idx[a]
            o = obs_d.get(a)
            if o is None:
                continue
            if self._has_mask_obs[i]:
                if self.discrete:
                    mask[i, : self.act_dims[i]] = o["action_mask"]
                    mask[i, self.act_dims[i] :] = 0.0
                o = o["observation"]
            elif self.discrete:
                am = info_d.get(a, {}).get("action_mask") if info_d else None
                mask[i] = self._mask_template[i]
                if am is not None:
                    mask[i, : self.act_dims[i]] = am
            if self._obs_is_box[i]:
                obs[i, : dims[i]] = np.reshape(o, -1)
            else:
                obs[i, : dims[i]] = np.asarray(spaces.flatten(self._obs_spaces[i], o))
        if not self.discrete:
            mask = self._mask_template.copy()
        return self._finish(obs, mask)

    def _finish(self, obs: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
        """Add the state, check finiteness and pack the observation dict."""
        if self._state_mode == "env":
            state = np.array(self.par_env.state(), dtype=np.float32).reshape(-1)  # (state_dim,)
            if state.shape[0] != self.state_dim:
                raise ValueError(f"JointEnv: state() returned {state.shape[0]} values, expected {self.state_dim}.")
        else:
            state = np.ascontiguousarray(obs[:, : self.max_local]).reshape(-1)
        if self.check_finite:
            if not np.isfinite(obs).all():
                row = int(np.flatnonzero(~np.isfinite(obs).all(axis=1))[0])
                raise ValueError(
                    f"JointEnv: observation of agent {self.agents[row]!r} holds NaN/inf at episode step "
                    f"{self._t} (0 = reset)."
                )
            if not np.isfinite(state).all():
                raise ValueError(f"JointEnv: state holds NaN/inf at episode step {self._t} (0 = reset).")
        if self.standardize_obs:
            obs = self._standardized(obs)
        return {"obs": obs, "state": state, "alive": self._alive.copy(), "action_mask": mask}

    def _standardized(self, obs: np.ndarray) -> np.ndarray:
        """Each live agent's real local entries z-scored by their own mean and std (MAT's MuJoCo obs)."""
        return standardize_rows(obs, self.obs_dims, self._alive > 0)

    def _merge_info(self, info_d: dict[str, Any], live: Sequence[str]) -> dict[str, Any]:
        """Env-level info: the keys of the agents' infos, first live agent (in order) winning."""
        if not info_d or not live:
            return {}
        first = info_d.get(live[0])
        if all(info_d.get(a) is first for a in live):
            out = dict(first) if first else {}
            out.pop("action_mask", None)
            return out
        out = {}
        for a in live:
            d = info_d.get(a)
            if d:
                for k, v in d.items():
                    if k not in out and k not in _INFO_SKIP:
                        out[k] = v
        return out


@functools.lru_cache(maxsize=64)
def _row_groups(obs_dims: tuple[int, ...]) -> tuple[tuple[int, slice | np.ndarray], ...]:
    """The agents grouped by local size (sizes > 1): ``(size, rows)``, ``rows`` a slice where they are adjacent."""
    dims = np.asarray(obs_dims)
    groups: list[tuple[int, slice | np.ndarray]] = []
    for d in np.unique(dims[dims > 1]).tolist():
        rows = np.flatnonzero(dims == d)
        adjacent = rows[-1] - rows[0] + 1 == len(rows)
        groups.append((d, slice(int(rows[0]), int(rows[-1]) + 1) if adjacent else rows))
    return tuple(groups)


def standardize_rows(obs: np.ndarray, obs_dims: Sequence[int], alive: np.ndarray) -> np.ndarray:
    """Z-score each live agent's real local entries by their own mean and standard deviation.

    Agents with the same local size are computed together, with the float32 ufuncs that
    ``ndarray.mean`` and ``ndarray.std`` run, in their order, so the numbers are those of the
    per-agent formula ``(x - x.mean()) / max(x.std(), 1e-8)`` on ``x = obs[i, :obs_dims[i]]``.
    The grouping is worked out once per ``obs_dims`` (a basic slice where the group's agents are
    adjacent, as in every MaMuJoCo task), so a step pays only the arithmetic.

    :param obs: ``(..., n_agents, obs_dim)`` joint observations (any leading batch dimensions)
    :param obs_dims: each agent's local size (entries past it, padding and one-hot id, are kept)
    :param alive: ``(..., n_agents)`` bool: rows of agents that left are kept as they are
    :return: a new array of ``obs``'s shape and dtype
    """
    out = obs.copy()
    for d, rows in _row_groups(tuple(obs_dims)):
        x = obs[..., rows, :d]  # (..., k, d)
        # the ufuncs of ndarray.mean and ndarray.std, in their order (same float32 results, less overhead)
        centred = x - np.add.reduce(x, axis=-1, keepdims=True) / d
        std = np.sqrt(np.add.reduce(centred * centred, axis=-1, keepdims=True) / d)
        z = centred / np.maximum(std, np.float32(1e-8))
        live = alive[..., rows]
        out[..., rows, :d] = z if live.all() else np.where(live[..., None], z, x)
    return out
