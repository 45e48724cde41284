"""N SMAX battles as one batched JAX state: an SB3 :class:`~stable_baselines3.common.vec_env.VecEnv`.

:class:`SMAXVecEnv` yields what ``DummyVecEnv`` gives around N registry envs
(``Monitor(SuccessInfo(envs.make_env(name)))``, the stack :func:`sb3_rpmat.experiment.make_env`
builds), without N device calls and N host copies per step:

- one jitted, vmapped call steps every battle, resets the finished ones (inside JAX) and
  builds the joint observation (local obs zeroed for agents that left, one-hot ids, state,
  ``alive``, action masks with only the no-op for agents that left);
- everything the host needs is packed in two arrays (one float32 row per env: the observation,
  the ended episode's last observation, the rewards; one bool row: who acted, done, terminated,
  won, finite), brought over by one ``jax.device_get``; the observation dicts are views of that
  buffer (copied once on the CPU, where JAX hands back read-only memory). The reset runs only
  on steps where some battle ended;
- it runs where JAX runs (``JAX_PLATFORMS``; :mod:`envs.smax` defaults it to ``cpu``).

Per env ``i`` the infos hold the keys of the per-env stack: ``won`` and ``is_success`` (1.0 once
the battle is won), ``agent_rewards`` ``(n_agents,)``, ``TimeLimit.truncated`` (True only when the
step limit ended the episode), and at an episode's end ``episode`` (``r`` return, ``l`` length,
``t`` seconds since construction, as SB3's ``Monitor``) and ``terminal_observation``. With the
same seeds and actions it follows the per-env adapter: each battle keeps its own PRNG key, split
as :class:`~envs.smax.SMAXParallelEnv` splits it, including at the automatic reset. The numbers
are the adapter's bit for bit at the tests' sizes (3-4 battles of 3m and 2s3z); with more battles
or a larger map XLA compiles the batched float arithmetic differently, so entries can differ in
their last bits (measured after one step: up to 4e-6 on 2s3z's state entries, which reach about
25, with 32 battles; 1e-8 on 3s5z_vs_3s6z's observations with 4), and long trajectories then
drift apart as another seed's would. On one machine the same code, lock, seed and ``n_envs``
repeat a run bit for bit; on another CPU model they need not, as the math libraries (XLA's, and
torch's for the policy) take other code paths there: an rpmat SMAX run made on an AMD EPYC CPU
differs from the same command's run on the Intel Xeon the committed results ran on from its
first evaluation.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.monitor import Monitor, ResultsWriter
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from envs.joint import JointEnv, standardize_rows
from envs.monitor import run_clock_start
from envs.smax import SMAXParallelEnv, _import_jax, _SMAXCore

OBS_KEYS = ("obs", "state", "alive", "action_mask")


def obs_layout(n_agents: int, obs_dim: int, state_dim: int, n_actions: int) -> list[tuple[str, tuple[int, ...]]]:
    """The joint observation's arrays, in the order they are packed in one float32 row per env."""
    return [("obs", (n_agents, obs_dim)), ("state", (state_dim,)), ("alive", (n_agents,)),
            ("action_mask", (n_agents, n_actions))]


def unpack(row: np.ndarray, layout: list[tuple[str, tuple[int, ...]]], start: int = 0) -> dict[str, np.ndarray]:
    """Views of the arrays packed in ``row`` ``(n_envs, F)`` from column ``start`` on (no copy)."""
    out = {}
    for key, shape in layout:
        size = int(np.prod(shape))
        out[key] = row[:, start:start + size].reshape((row.shape[0], *shape))
        start += size
    return out


@functools.lru_cache(maxsize=16)
def _batched(core: _SMAXCore) -> tuple[Any, Any]:
    """Jitted batched ``reset(keys, dead_mask)`` and ``step(keys, states, actions, max_steps, noops, dead_mask)``
    for ``core``'s map (compiled once per number of envs).

    ``reset`` returns ``(keys, states, packed, finite)``; ``step`` returns ``(keys, states, packed, flags)``:
    ``packed`` ``(n_envs, F)`` float32 holds the observation to act on (a new episode's where one ended)
    laid out by :func:`obs_layout`, then (``step`` only) the last observation of the step and the
    agents' rewards ``(n_agents,)``; ``flags`` ``(n_envs, n_agents + 4)`` bool: the agents that took
    part in the step, done, terminated, won, finite.
    """
    jax = _import_jax()
    import jax.numpy as jnp

    env = core.env
    agents = list(env.agents)
    n = env.num_allies
    ids = jnp.eye(n, dtype=jnp.float32)

    def joint(state: Any, obs: dict, present: Any, dead_mask: Any) -> tuple[Any, Any]:
        """One battle's joint observation packed in one row, and whether it is finite."""
        local = jnp.stack([obs[a] for a in agents]).astype(jnp.float32)  # (n, obs_size)
        local = jnp.where(present[:, None], local, 0.0)
        avail = env.get_avail_actions(state)
        mask = jnp.stack([avail[a] for a in agents]).astype(jnp.float32)  # (n, n_actions)
        world = obs["world_state"].astype(jnp.float32)  # (state_dim,)
        row = jnp.concatenate([
            jnp.concatenate([local, ids], axis=1).reshape(-1),  # obs (n, obs_size + n)
            world,
            present.astype(jnp.float32),  # alive (n,)
            jnp.where(present[:, None], mask, dead_mask).reshape(-1),  # action_mask (n, n_actions)
        ])
        return row, jnp.isfinite(local).all() & jnp.isfinite(world).all()

    def reset_one(key: Any, dead_mask: Any) -> tuple:
        key, sub = jax.random.split(key)
        obs, state = env.reset(sub)
        row, finite = joint(state, obs, jnp.ones(n, dtype=bool), dead_mask)
        return key, state, row, finite

    def step_one(key: Any, state: Any, actions: Any, max_steps: Any, noops: Any, dead_mask: Any) -> tuple:
        before = state.state.unit_alive[:n]  # (n,) the agents still in the episode
        act = jnp.where(before, actions, noops).astype(jnp.int32)
        key, sub = jax.random.split(key)
        obs, state, rewards, _, _ = env.step_env(sub, state, {a: act[i] for i, a in enumerate(agents)})
        alive = state.state.unit_alive
        allies_dead, enemies_dead = ~jnp.any(alive[:n]), ~jnp.any(alive[n:])
        decided = allies_dead | enemies_dead
        done = decided | (state.state.step >= max_steps)
        # at the last step the agents that took part keep their final observation
        last, finite = joint(state, obs, jnp.where(done, before, alive[:n]), dead_mask)
        reward = jnp.stack([rewards[a] for a in agents]).astype(jnp.float32)  # (n,)
        terminated = done & (decided | jnp.any(before & ~alive[:n]))
        won = enemies_dead & ~allies_dead
        flags = jnp.concatenate([before, jnp.stack([done, terminated, won, finite & jnp.isfinite(reward).all()])])
        return key, state, last, reward, flags

    reset_all = jax.vmap(reset_one, in_axes=(0, None))
    step_all = jax.vmap(step_one, in_axes=(0, 0, 0, None, None, None))

    def step(keys: Any, states: Any, actions: Any, max_steps: Any, noops: Any, dead_mask: Any) -> tuple:
        keys, states, last, reward, flags = step_all(keys, states, actions, max_steps, noops, dead_mask)
        done = flags[:, n]  # (n_envs,)

        def restart(carry: tuple) -> tuple:  # the battles that ended start again (their keys split once more)
            keys, states = carry
            new_keys, new_states, first, finite = reset_all(keys, dead_mask)

            def pick(a: Any, b: Any) -> Any:
                return jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b)

            tree_map = jax.tree_util.tree_map
            return tree_map(pick, new_keys, keys), tree_map(pick, new_states, states), pick(first, last), finite

        def carry_on(carry: tuple) -> tuple:
            return (*carry, last, jnp.ones_like(done))

        keys, states, first, finite = jax.lax.cond(done.any(), restart, carry_on, (keys, states))
        flags = flags.at[:, n + 3].set(flags[:, n + 3] & finite)
        return keys, states, jnp.concatenate([first, last, reward], axis=1), flags

    return jax.jit(reset_all), jax.jit(step)


class SMAXVecEnv(VecEnv):
    """``n_envs`` battles of one registered SMAX env, stepped together in JAX.

    :param env: a registered SMAX name (``"smax_3m"``, ``"smax_3s5z_vs_3s6z"``, ...; see
        :func:`envs.list_envs`)
    :param n_envs: number of battles
    :param monitor_dir: folder for ``<i>.monitor.csv``, one per battle in SB3's ``Monitor``
        format (``None``: none written)
    :param append_monitor: append to existing monitor files (resuming a run)
    :param env_kwargs: what :func:`envs.make_env` takes for this env (``max_steps``,
        ``enemy_shoots``, ``check_finite``, ``noop_action``, ``standardize_obs``, ...)
    """

    def __init__(
        self,
        env: str = "smax_3s5z_vs_3s6z",
        n_envs: int = 1,
        monitor_dir: str | os.PathLike | None = None,
        append_monitor: bool = False,
        **env_kwargs: Any,
    ) -> None:
        import envs

        if n_envs < 1:
            raise ValueError(f"SMAXVecEnv: n_envs must be >= 1, got {n_envs}")
        proto = envs.make_env(env, **env_kwargs)
        if not isinstance(proto, JointEnv) or not isinstance(proto.par_env, SMAXParallelEnv):
            raise ValueError(f"SMAXVecEnv steps SMAX envs only (smax_<map>); {env!r} is not one: use DummyVecEnv")
        par: SMAXParallelEnv = proto.par_env
        self.env_name = env
        #: the joint env describing each battle (spaces, agents, no-ops); it is never stepped
        self.proto = proto
        self._jax = _import_jax()
        self._reset_fn, self._step_fn = _batched(par._core)
        self._max_steps = int(par.max_steps)
        # what the adapter sends SMAX for agents that left (the joint env's noop_action only sets their masks)
        self._noops = np.full(proto.n_agents, par.noop_action, dtype=np.int32)
        self._dead_mask = proto._dead_mask.copy()
        self._n_actions = proto.n_actions
        self._layout = obs_layout(proto.n_agents, proto.obs_dim, proto.state_dim, proto.n_actions)
        self._width = sum(int(np.prod(shape)) for _, shape in self._layout)  # floats per observation
        self._keys: Any = None
        self._states: Any = None
        self._returns = np.zeros(n_envs)
        self._lengths = np.zeros(n_envs, dtype=np.int64)
        self._actions: np.ndarray | None = None
        self.t_start = time.time()
        self._writers: list[ResultsWriter] | None = None
        if monitor_dir is not None and append_monitor:  # a resumed run's clock starts at its first start
            self.t_start = run_clock_start(os.path.join(str(monitor_dir), "0.monitor.csv")) or self.t_start
        if monitor_dir is not None:
            header: dict[str, float | str] = {"t_start": self.t_start, "env_id": "None"}
            self._writers = [
                ResultsWriter(os.path.join(str(monitor_dir), str(i)), header=header,
                              override_existing=not append_monitor)
                for i in range(n_envs)
            ]
        super().__init__(n_envs, proto.observation_space, proto.action_space)

    # ------------------------------------------------------------------ VecEnv API
    def reset(self) -> VecEnvObs:
        seeds = [int(np.random.SeedSequence().generate_state(1)[0]) if s is None and self._keys is None else s
                 for s in self._seeds]
        if any(s is not None for s in seeds):
            old = None if self._keys is None else np.asarray(self._keys)
            keys = np.stack([np.asarray(self._jax.random.PRNGKey(s)) if s is not None else old[i]  # type: ignore[index]
                             for i, s in enumerate(seeds)])
        else:
            keys = self._keys
        self._keys, self._states, packed, finite = self._reset_fn(keys, self._dead_mask)
        packed, finite = self._jax.device_get((packed, finite))  # (n_envs, F), (n_envs,)
        self._check(finite, at_reset=True)
        self._returns[:] = 0.0
        self._lengths[:] = 0
        self.reset_infos = [{"won": 0.0} for _ in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return self._finish(self._writeable(packed))

    def step_async(self, actions: np.ndarray) -> None:
        act = np.asarray(actions).reshape(self.num_envs, -1)  # (n_envs, n_agents)
        if act.shape[1] != self.proto.n_agents:
            raise ValueError(f"SMAXVecEnv: expected actions of shape {(self.num_envs, self.proto.n_agents)}, "
                             f"got {np.shape(actions)}")
        if ((act < 0) | (act >= self._n_actions)).any():
            env, agent = np.argwhere((act < 0) | (act >= self._n_actions))[0]
            raise ValueError(f"SMAXVecEnv: action {act[env, agent]} of agent {self.proto.agents[agent]!r} in env "
                             f"{env} is outside [0, {self._n_actions}).")
        self._actions = act.astype(np.int32)

    def step_wait(self) -> VecEnvStepReturn:
        if self._states is None or self._actions is None:
            raise RuntimeError("SMAXVecEnv: call reset() before step()")
        self._keys, self._states, packed, flags = self._step_fn(
            self._keys, self._states, self._actions, self._max_steps, self._noops, self._dead_mask)
        self._actions = None
        packed, flags = self._jax.device_get((packed, flags))  # the step's one copy to the host
        packed = self._writeable(packed)  # (n_envs, 2 F + n_agents)
        n, w = self.proto.n_agents, self._width
        before, (done, terminated, won, finite) = flags[:, :n], flags[:, n:].T
        self._check(finite, at_reset=False)
        reward = packed[:, 2 * w:].astype(np.float64)  # (n_envs, n_agents)
        team = self._team_reward(reward, before)  # (n_envs,)
        agent_rewards = np.where(before, reward, 0.0)
        self._returns += team
        self._lengths += 1
        obs, last = self._finish(packed), self._finish(packed, start=w)
        infos: list[dict[str, Any]] = []
        for i in range(self.num_envs):
            flag = float(won[i])
            info: dict[str, Any] = {"won": flag, "agent_rewards": agent_rewards[i], "is_success": flag,
                                    "TimeLimit.truncated": bool(done[i] and not terminated[i])}
            if done[i]:
                episode = {"r": round(float(self._returns[i]), 6), "l": int(self._lengths[i]),
                           "t": round(time.time() - self.t_start, 6)}
                if self._writers is not None:
                    self._writers[i].write_row(episode)
                info["episode"] = episode
                info["terminal_observation"] = {k: last[k][i] for k in OBS_KEYS}
                self._returns[i], self._lengths[i] = 0.0, 0
                self.reset_infos[i] = {"won": 0.0}
            infos.append(info)
        return obs, team.astype(np.float32), done.astype(bool), infos

    def close(self) -> None:
        for writer in self._writers or ():
            writer.close()
        self._writers = None

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """An attribute of the joint env that describes every battle (the same for all indices)."""
        value = getattr(self.proto, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(f"SMAXVecEnv: the battles share one configuration; build a new SMAXVecEnv to change "
                             f"{attr_name!r}")

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        """Call a method of the joint env that describes every battle; stepping and resetting go through the VecEnv."""
        if method_name in ("reset", "step", "close", "render"):
            raise AttributeError(f"SMAXVecEnv: call the VecEnv's own {method_name}() instead of env_method")
        method = getattr(self.proto, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """True for SB3's ``Monitor``: the episode infos are the ones it adds."""
        return [issubclass(Monitor, wrapper_class) for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None for _ in range(self.num_envs)]

    # ------------------------------------------------------------------ helpers
    def _team_reward(self, reward: np.ndarray, before: np.ndarray) -> np.ndarray:
        """The joint env's team reward: the shared value, else the mean (or sum) over the agents that acted."""
        first = reward[np.arange(self.num_envs), before.argmax(axis=1)]  # (n_envs,)
        shared = ((reward == first[:, None]) | ~before).all(axis=1)
        total = np.where(before, reward, 0.0).sum(axis=1)
        other = total if self.proto.team_reward == "sum" else total / np.maximum(before.sum(axis=1), 1)
        return np.where(shared, first, other)

    @staticmethod
    def _writeable(packed: np.ndarray) -> np.ndarray:
        """``packed`` itself, or a copy where JAX handed back a read-only buffer (the CPU's)."""
        return packed if packed.flags.writeable else np.array(packed)

    def _finish(self, packed: np.ndarray, start: int = 0) -> dict[str, np.ndarray]:
        """The observation dict (views of ``packed`` from column ``start``), z-scored obs if the env asks."""
        out = unpack(packed, self._layout, start)
        if self.proto.standardize_obs:
            out["obs"] = standardize_rows(out["obs"], self.proto.obs_dims, out["alive"] > 0)
        return out

    def _check(self, finite: np.ndarray, at_reset: bool) -> None:
        if self.proto.check_finite and not finite.all():
            env = int(np.flatnonzero(~finite)[0])
            where = "reset" if at_reset else "a step"
            raise ValueError(f"SMAXVecEnv: env {env} gave a NaN/inf observation, state or reward at {where}")
