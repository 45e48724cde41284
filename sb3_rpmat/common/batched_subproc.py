"""``BatchedSubprocVecEnv``: SB3's subprocess vectorisation with several envs per worker process.

SB3's ``SubprocVecEnv`` starts one process per env and makes one pipe round trip per env and
step. On a machine with few cores and cheap env steps (ant8x1: 0.3 ms) those round trips and
the context switches between 8-40 processes cost as much as the physics. Here each of
``n_workers`` processes (one per core by default) holds a ``DummyVecEnv`` of its share of the
envs, so a step of the whole vector is one round trip per worker; the auto-reset, the
``terminal_observation`` / ``TimeLimit.truncated`` infos, the seeds and the reset options are
those of ``DummyVecEnv``, envs keep their global order.

"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Any, cast

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import CloudpickleWrapper, VecEnvIndices, VecEnvObs, VecEnvStepReturn


class WorkerError(RuntimeError):
    """An env raised inside a :class:`BatchedSubprocVecEnv` worker (the message has its traceback)."""


def _answer(venv: DummyVecEnv, cmd: str, data: Any) -> Any:
    """What a worker's ``DummyVecEnv`` returns for one command."""
    if cmd == "step":
        venv.step_async(data)
        return venv.step_wait()
    if cmd == "reset":
        seeds, options = data
        venv._seeds, venv._options = list(seeds), list(options)
        obs = venv.reset()
        return obs, venv.reset_infos
    if cmd == "call":  # (kind, name, args, kwargs, local indices)
        kind, name, args, kwargs, indices = data
        if kind == "get_attr":
            return venv.get_attr(name, indices)
        if kind == "set_attr":
            return venv.set_attr(name, args[0], indices)
        if kind == "env_method":
            return venv.env_method(name, *args, indices=indices, **kwargs)
        if kind == "env_is_wrapped":
            return venv.env_is_wrapped(args[0], indices)
        raise ValueError(f"unknown call {kind!r}")
    if cmd == "render":
        return venv.get_images()
    if cmd == "spaces":
        return venv.observation_space, venv.action_space
    raise ValueError(f"unknown command {cmd!r}")


def _serve(remote: Connection, parent: Connection, env_fns: CloudpickleWrapper) -> None:
    """Worker loop: a ``DummyVecEnv`` of this worker's envs answers one command per message.

    Answers are ``(True, result)``, or ``(False, (exception, traceback text))`` when the envs
    raised: the worker stays up and the main process re-raises.
    """
    parent.close()
    venv = DummyVecEnv(env_fns.var)
    try:
        while True:
            cmd, data = remote.recv()
            if cmd == "close":
                venv.close()
                remote.close()
                return
            try:
                answer: tuple[bool, Any] = (True, _answer(venv, cmd, data))
            except Exception as exc:  # noqa: BLE001 - sent to the main process, which raises
                answer = (False, (exc, traceback.format_exc()))
            remote.send(answer)
    except (EOFError, KeyboardInterrupt):
        venv.close()


def _receive(remote: Connection) -> Any:
    ok, result = remote.recv()
    if not ok:
        exc, text = result
        if isinstance(exc, AttributeError):  # VecEnv callers (has_attr, wrappers) expect this type
            raise AttributeError(f"{exc} (in a BatchedSubprocVecEnv worker)") from None
        raise WorkerError(f"an env raised in a BatchedSubprocVecEnv worker:\n{text}") from exc
    return result


def _concat(parts: Sequence[Any]) -> Any:
    """Concatenate per-worker observations (arrays, or dicts / tuples of arrays) along the env axis."""
    first = parts[0]
    if isinstance(first, dict):
        return {key: np.concatenate([p[key] for p in parts]) for key in first}
    if isinstance(first, tuple):
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(len(first)))
    return np.concatenate(parts)


class BatchedSubprocVecEnv(VecEnv):
    """Vectorised env whose envs run in ``n_workers`` processes, several envs per process.

    :param env_fns: one factory per env (as for ``SubprocVecEnv``)
    :param n_workers: worker processes (default: ``os.cpu_count()``, at most one per env); env
        ``i`` runs in worker ``i * n_workers // len(env_fns)``, so the envs split into contiguous,
        near-equal slices
    :param start_method: ``multiprocessing`` start method (default as in ``SubprocVecEnv``:
        ``"forkserver"`` where available, else ``"spawn"``)
    """

    def __init__(
        self, env_fns: list[Callable[[], gym.Env]], n_workers: int | None = None, start_method: str | None = None
    ) -> None:
        n_envs = len(env_fns)
        if n_envs == 0:
            raise ValueError("BatchedSubprocVecEnv needs at least one env factory")
        n_workers = min(n_envs, n_workers or os.cpu_count() or 1)
        if n_workers < 1:
            raise ValueError(f"n_workers must be at least 1, got {n_workers}")
        bounds = [w * n_envs // n_workers for w in range(n_workers + 1)]
        self.slices = [slice(bounds[w], bounds[w + 1]) for w in range(n_workers)]
        if start_method is None:
            start_method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
        ctx = mp.get_context(start_method)
        self.remotes: list[Connection] = []
        self.processes = []
        for part in self.slices:
            remote, work_remote = ctx.Pipe()
            proc = ctx.Process(  # type: ignore[attr-defined]
                target=_serve, args=(work_remote, remote, CloudpickleWrapper(env_fns[part])), daemon=True
            )
            proc.start()
            work_remote.close()
            self.remotes.append(remote)
            self.processes.append(proc)
        self.in_flight = [False] * n_workers
        self.closed = False
        self.remotes[0].send(("spaces", None))
        observation_space, action_space = _receive(self.remotes[0])
        super().__init__(n_envs, observation_space, action_space)

    @property
    def n_workers(self) -> int:
        return len(self.remotes)

    # stepping ---------------------------------------------------------------------------------
    def step_async(self, actions: np.ndarray) -> None:
        for group, part in enumerate(self.slices):
            self.step_group_async(group, actions[part])

    def step_wait(self) -> VecEnvStepReturn:
        results = [self.step_group_wait(group) for group in range(self.n_workers)]
        obs, rewards, dones, infos = zip(*results)
        return _concat(obs), np.concatenate(rewards), np.concatenate(dones), [i for part in infos for i in part]

    def step_group_async(self, group: int, actions: np.ndarray) -> None:
        """Send actions to the envs of one worker, ``self.slices[group]`` (``actions`` for those only)."""
        if self.in_flight[group]:
            raise RuntimeError(f"group {group} is still stepping: call step_group_wait({group}) first")
        self.remotes[group].send(("step", actions))
        self.in_flight[group] = True

    def step_group_wait(self, group: int) -> VecEnvStepReturn:
        """The step results of one worker's envs."""
        if not self.in_flight[group]:
            raise RuntimeError(f"group {group} has no step in flight")
        self.in_flight[group] = False
        return _receive(self.remotes[group])

    @property
    def waiting(self) -> bool:
        return any(self.in_flight)

    def reset(self) -> VecEnvObs:
        for remote, part in zip(self.remotes, self.slices):
            remote.send(("reset", (self._seeds[part], self._options[part])))
        results = [_receive(remote) for remote in self.remotes]
        self.reset_infos = [info for _, infos in results for info in infos]
        self._reset_seeds()
        self._reset_options()
        return _concat([obs for obs, _ in results])

    # attributes and methods of the envs -------------------------------------------------------
    def _by_worker(self, indices: VecEnvIndices) -> list[tuple[int, list[int]]]:
        """``indices`` as (worker, local indices) in the order the envs appear."""
        groups: dict[int, list[int]] = {}
        for i in self._get_indices(indices):
            worker = next(w for w, part in enumerate(self.slices) if part.start <= i < part.stop)
            groups.setdefault(worker, []).append(i - self.slices[worker].start)
        return list(groups.items())

    def _call(self, kind: str, name: str | None, args: tuple, kwargs: dict, indices: VecEnvIndices) -> list[Any]:
        groups = self._by_worker(indices)
        for worker, local in groups:
            self.remotes[worker].send(("call", (kind, name, args, kwargs, local)))
        out: list[Any] = []
        answers = []
        for worker, _ in groups:  # receive every answer before raising one's error
            try:
                answers.append((True, _receive(self.remotes[worker])))
            except Exception as exc:  # noqa: BLE001
                answers.append((False, exc))
        for ok, result in answers:
            if not ok:
                raise result
            if result is not None:
                out.extend(result)
        return out

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return self._call("get_attr", attr_name, (), {}, indices)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        self._call("set_attr", attr_name, (value,), {}, indices)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        return self._call("env_method", method_name, method_args, method_kwargs, indices)

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return self._call("env_is_wrapped", None, (wrapper_class,), {}, indices)

    def get_images(self) -> Sequence[np.ndarray | None]:
        if self.render_mode != "rgb_array":
            return [None] * self.num_envs
        for remote in self.remotes:
            remote.send(("render", None))
        return [img for remote in self.remotes for img in _receive(remote)]

    def close(self) -> None:
        if self.closed:
            return
        for group, remote in enumerate(self.remotes):
            if self.in_flight[group]:
                remote.recv()  # the step in flight; its result or error no longer matters
            remote.send(("close", None))
        for proc in self.processes:
            proc.join()
        self.closed = True


class GroupedVecNormalize(VecNormalize):
    """``VecNormalize`` whose group steps (of a :class:`BatchedSubprocVecEnv`) are normalised too.

    A group step updates the statistics with that group's observations and its slice of the
    discounted returns, as a whole step does with all envs.
    """

    def step_group_async(self, group: int, actions: np.ndarray) -> None:
        cast(BatchedSubprocVecEnv, self.venv).step_group_async(group, actions)

    def step_group_wait(self, group: int) -> VecEnvStepReturn:
        part = cast(BatchedSubprocVecEnv, self.venv).slices[group]
        raw, rewards, dones, infos = cast(BatchedSubprocVecEnv, self.venv).step_group_wait(group)
        obs = cast("np.ndarray | dict[str, np.ndarray]", raw)
        if isinstance(self.old_obs, dict) and isinstance(obs, dict):
            for key in self.old_obs:
                self.old_obs[key][part] = obs[key]
        elif isinstance(self.old_obs, np.ndarray) and len(self.old_obs) == self.num_envs:
            self.old_obs[part] = obs
        if self.old_reward is not None and len(self.old_reward) == self.num_envs:
            self.old_reward[part] = rewards
        if self.training and self.norm_obs:
            if isinstance(obs, dict) and isinstance(self.obs_rms, dict):
                for key in self.obs_rms:
                    self.obs_rms[key].update(obs[key])
            elif isinstance(obs, np.ndarray) and not isinstance(self.obs_rms, dict):
                self.obs_rms.update(obs)
        normalized = self.normalize_obs(obs)
        if self.training:
            self.returns[part] = self.returns[part] * self.gamma + rewards
            self.ret_rms.update(self.returns[part])
        scaled = self.normalize_reward(rewards)
        for idx, done in enumerate(dones):
            if done and "terminal_observation" in infos[idx]:
                infos[idx]["terminal_observation"] = self.normalize_obs(infos[idx]["terminal_observation"])
        self.returns[part][dones] = 0
        return normalized, scaled, dones, infos


def env_groups(env: VecEnv) -> list[slice] | None:
    """The env slices ``env`` can step separately, or ``None`` (one group, or another wrapper chain).

    Only a :class:`BatchedSubprocVecEnv` with several workers, bare or inside a
    :class:`GroupedVecNormalize`, qualifies: any other wrapper would be bypassed by a group step.
    """
    inner = env.venv if isinstance(env, GroupedVecNormalize) else env
    if type(inner) is BatchedSubprocVecEnv and inner.n_workers > 1:
        return list(inner.slices)
    return None
