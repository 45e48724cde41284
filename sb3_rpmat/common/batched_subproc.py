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
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv
from stable_baselines3.common.vec_env.base_vec_env import CloudpickleWrapper, VecEnvIndices, VecEnvObs, VecEnvStepReturn


def _serve(remote: Connection, parent: Connection, env_fns: CloudpickleWrapper) -> None:
    """Worker loop: a ``DummyVecEnv`` of this worker's envs answers one command per message."""
    parent.close()
    venv = DummyVecEnv(env_fns.var)
    try:
        while True:
            cmd, data = remote.recv()
            if cmd == "step":
                venv.step_async(data)
                remote.send(venv.step_wait())
            elif cmd == "reset":
                seeds, options = data
                venv._seeds, venv._options = list(seeds), list(options)
                obs = venv.reset()
                remote.send((obs, venv.reset_infos))
            elif cmd == "call":  # (kind, name, args, kwargs, local indices)
                kind, name, args, kwargs, indices = data
                if kind == "get_attr":
                    remote.send(venv.get_attr(name, indices))
                elif kind == "set_attr":
                    remote.send(venv.set_attr(name, args[0], indices))
                elif kind == "env_method":
                    remote.send(venv.env_method(name, *args, indices=indices, **kwargs))
                elif kind == "env_is_wrapped":
                    remote.send(venv.env_is_wrapped(args[0], indices))
                else:
                    raise ValueError(f"unknown call {kind!r}")
            elif cmd == "render":
                remote.send(venv.get_images())
            elif cmd == "spaces":
                remote.send((venv.observation_space, venv.action_space))
            elif cmd == "close":
                venv.close()
                remote.close()
                return
            else:
                raise ValueError(f"unknown command {cmd!r}")
    except (EOFError, KeyboardInterrupt):
        venv.close()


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
            proc = ctx.Process(target=_serve, args=(work_remote, remote, CloudpickleWrapper(env_fns[part])), daemon=True)
            proc.start()
            work_remote.close()
            self.remotes.append(remote)
            self.processes.append(proc)
        self.waiting = False
        self.closed = False
        self.remotes[0].send(("spaces", None))
        observation_space, action_space = self.remotes[0].recv()
        super().__init__(n_envs, observation_space, action_space)

    @property
    def n_workers(self) -> int:
        return len(self.remotes)

    # stepping ---------------------------------------------------------------------------------
    def step_async(self, actions: np.ndarray) -> None:
        for remote, part in zip(self.remotes, self.slices):
            remote.send(("step", actions[part]))
        self.waiting = True

    def step_wait(self) -> VecEnvStepReturn:
        results = [remote.recv() for remote in self.remotes]
        self.waiting = False
        obs, rewards, dones, infos = zip(*results)
        return _concat(obs), np.concatenate(rewards), np.concatenate(dones), [i for part in infos for i in part]

    def reset(self) -> VecEnvObs:
        for remote, part in zip(self.remotes, self.slices):
            remote.send(("reset", (self._seeds[part], self._options[part])))
        results = [remote.recv() for remote in self.remotes]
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
        for worker, _ in groups:
            result = self.remotes[worker].recv()
            if result is not None:
                out.extend(result)
        return out

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return self._call("get_attr", attr_name, (), {}, indices)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        self._call("set_attr", attr_name, (value,), {}, indices)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any) -> list[Any]:
        return self._call("env_method", method_name, method_args, method_kwargs, indices)

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return self._call("env_is_wrapped", None, (wrapper_class,), {}, indices)

    def get_images(self) -> Sequence[np.ndarray | None]:
        if self.render_mode != "rgb_array":
            return [None] * self.num_envs
        for remote in self.remotes:
            remote.send(("render", None))
        return [img for remote in self.remotes for img in remote.recv()]

    def close(self) -> None:
        if self.closed:
            return
        for remote in self.remotes:
            if self.waiting:
                remote.recv()
            remote.send(("close", None))
        for proc in self.processes:
            proc.join()
        self.closed = True
