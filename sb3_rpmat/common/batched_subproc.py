"""``BatchedSubprocVecEnv``: SB3's subprocess vectorisation with several envs per worker process.

SB3's ``SubprocVecEnv`` starts one process per env and makes one pipe round trip per env and
step. On a machine with few cores and cheap env steps (ant8x1: 0.3 ms) those round trips and
the context switches between 8-40 processes cost as much as the physics. Here each of
``n_workers`` processes holds ``DummyVecEnv`` s of its share of the envs, so a step of the whole
vector is one round trip per worker; the auto-reset, the ``terminal_observation`` /
``TimeLimit.truncated`` infos, the seeds and the reset options are those of ``DummyVecEnv``, and
envs keep their global order.

Groups: with ``n_groups > 1`` the envs form that many contiguous groups, each spread over the
workers, and a group can be stepped on its own (:meth:`BatchedSubprocVecEnv.step_group_async`
/ :meth:`~BatchedSubprocVecEnv.step_group_wait`), so that a caller computes one group's actions
while the workers step another (``RPMAT.collect_rollouts`` does, see :func:`env_groups`). A
worker runs its commands in order, so one worker holding two groups alternates between them
while the main process acts: on 2 cores, one worker and two groups keep both cores busy
without a third process competing for them. :class:`GroupedVecNormalize` is the
``VecNormalize`` that passes group steps through.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback
from collections import deque
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Any, cast

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import CloudpickleWrapper, VecEnvIndices, VecEnvObs, VecEnvStepReturn


class WorkerError(RuntimeError):
    """An env raised inside a :class:`BatchedSubprocVecEnv` worker (the message has its traceback)."""


def _answer(venvs: dict[int, DummyVecEnv], cmd: str, data: Any) -> Any:
    """What a worker's ``DummyVecEnv`` s (one per group it holds) return for one command."""
    if cmd == "step":  # (group, actions)
        group, actions = data
        venvs[group].step_async(actions)
        return venvs[group].step_wait()
    if cmd == "reset":  # {group: (seeds, options)} -> {group: (obs, reset_infos)}
        reset: dict[int, Any] = {}
        for group, (seeds, options) in data.items():
            venv = venvs[group]
            venv._seeds, venv._options = list(seeds), list(options)
            reset[group] = (venv.reset(), venv.reset_infos)
        return reset
    if cmd == "call":  # (kind, name, args, kwargs, [(group, local index)]) -> one result per index
        kind, name, args, kwargs, targets = data
        out: list[Any] = []
        for group, local in targets:
            venv = venvs[group]
            if kind == "get_attr":
                out.extend(venv.get_attr(name, [local]))
            elif kind == "set_attr":
                venv.set_attr(name, args[0], [local])
                out.append(None)
            elif kind == "env_method":
                out.extend(venv.env_method(name, *args, indices=[local], **kwargs))
            elif kind == "env_is_wrapped":
                out.extend(venv.env_is_wrapped(args[0], [local]))
            else:
                raise ValueError(f"unknown call {kind!r}")
        return out
    if cmd == "render":
        return {group: venv.get_images() for group, venv in venvs.items()}
    if cmd == "spaces":
        venv = next(iter(venvs.values()))
        return venv.observation_space, venv.action_space
    raise ValueError(f"unknown command {cmd!r}")


def _serve(remote: Connection, parent: Connection, env_fns: CloudpickleWrapper) -> None:
    """Worker loop: ``DummyVecEnv`` s of this worker's envs answer one command per message.

    ``env_fns.var`` maps each group to this worker's factories of it. Answers are
    ``(True, result)``, or ``(False, (exception, traceback text))`` when the envs raised: the
    worker stays up and the main process re-raises.
    """
    parent.close()
    venvs = {group: DummyVecEnv(fns) for group, fns in env_fns.var.items()}
    try:
        while True:
            cmd, data = remote.recv()
            if cmd == "close":
                for venv in venvs.values():
                    venv.close()
                remote.close()
                return
            try:
                answer: tuple[bool, Any] = (True, _answer(venvs, cmd, data))
            except Exception as exc:  # noqa: BLE001 - sent to the main process, which raises
                answer = (False, (exc, traceback.format_exc()))
            remote.send(answer)
    except (EOFError, KeyboardInterrupt):
        for venv in venvs.values():
            venv.close()


def _raise_for(answer: tuple[bool, Any]) -> Any:
    ok, result = answer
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


def _merge(results: Sequence[VecEnvStepReturn]) -> VecEnvStepReturn:
    """Step results of consecutive env slices as one."""
    obs, rewards, dones, infos = zip(*results)
    return _concat(obs), np.concatenate(rewards), np.concatenate(dones), [i for part in infos for i in part]


def _split(n: int, parts: int) -> list[tuple[int, int]]:
    """``[start, stop)`` of ``parts`` contiguous, near-equal pieces of ``range(n)`` (some may be empty)."""
    bounds = [p * n // parts for p in range(parts + 1)]
    return [(bounds[p], bounds[p + 1]) for p in range(parts)]


class BatchedSubprocVecEnv(VecEnv):
    """Vectorised env whose envs run in ``n_workers`` processes, several envs per process.

    :param env_fns: one factory per env (as for ``SubprocVecEnv``)
    :param n_workers: worker processes (default: ``os.cpu_count()``; at most one per env)
    :param n_groups: env groups that can be stepped on their own (default 1; at most one per
        env). Group ``g`` holds contiguous envs, spread contiguously over the workers
    :param start_method: ``multiprocessing`` start method (default as in ``SubprocVecEnv``:
        ``"forkserver"`` where available, else ``"spawn"``)
    """

    def __init__(
        self,
        env_fns: list[Callable[[], gym.Env]],
        n_workers: int | None = None,
        n_groups: int = 1,
        start_method: str | None = None,
    ) -> None:
        n_envs = len(env_fns)
        if n_envs == 0:
            raise ValueError("BatchedSubprocVecEnv needs at least one env factory")
        if (n_workers is not None and n_workers < 1) or n_groups < 1:
            raise ValueError(f"n_workers and n_groups must be at least 1, got {n_workers} and {n_groups}")
        n_groups = min(n_groups, n_envs)
        self.slices = [slice(a, b) for a, b in _split(n_envs, n_groups)]  # the groups
        workers = min(n_workers or os.cpu_count() or 1, max(part.stop - part.start for part in self.slices))
        # (worker, global slice) pieces of each group; a worker may hold nothing of a small group
        self._pieces: list[list[tuple[int, slice]]] = []
        owned: list[dict[int, list[Callable[[], gym.Env]]]] = [{} for _ in range(workers)]
        for group, part in enumerate(self.slices):
            pieces = []
            for worker, (a, b) in enumerate(_split(part.stop - part.start, workers)):
                if b > a:
                    piece = slice(part.start + a, part.start + b)
                    pieces.append((worker, piece))
                    owned[worker][group] = env_fns[piece]
            self._pieces.append(pieces)
        if start_method is None:
            start_method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
        ctx = mp.get_context(start_method)
        self.remotes: list[Connection] = []
        self.processes = []
        for worker_fns in owned:
            remote, work_remote = ctx.Pipe()
            proc = ctx.Process(  # type: ignore[attr-defined]
                target=_serve, args=(work_remote, remote, CloudpickleWrapper(worker_fns)), daemon=True
            )
            proc.start()
            work_remote.close()
            self.remotes.append(remote)
            self.processes.append(proc)
        self.in_flight = [False] * n_groups
        self._queued: list[deque[int]] = [deque() for _ in range(workers)]  # groups sent to each worker, in order
        self._arrived: dict[tuple[int, int], tuple[bool, Any]] = {}  # (worker, group) -> answer read early
        self.closed = False
        self.remotes[0].send(("spaces", None))
        observation_space, action_space = _raise_for(self.remotes[0].recv())
        super().__init__(n_envs, observation_space, action_space)

    @property
    def n_workers(self) -> int:
        return len(self.remotes)

    @property
    def n_groups(self) -> int:
        return len(self.slices)

    @property
    def waiting(self) -> bool:
        return any(self.in_flight)

    def _idle(self, what: str) -> None:
        if self.waiting:
            raise RuntimeError(f"{what} while a step is in flight: wait for it first")

    # stepping ---------------------------------------------------------------------------------
    def step_async(self, actions: np.ndarray) -> None:
        for group, part in enumerate(self.slices):
            self.step_group_async(group, actions[part])

    def step_wait(self) -> VecEnvStepReturn:
        return _merge([self.step_group_wait(group) for group in range(self.n_groups)])

    def step_group_async(self, group: int, actions: np.ndarray) -> None:
        """Send actions to the envs of group ``group``, ``self.slices[group]`` (``actions`` for those only)."""
        if self.in_flight[group]:
            raise RuntimeError(f"group {group} is still stepping: call step_group_wait({group}) first")
        start = self.slices[group].start
        for worker, piece in self._pieces[group]:
            self.remotes[worker].send(("step", (group, actions[piece.start - start : piece.stop - start])))
            self._queued[worker].append(group)
        self.in_flight[group] = True

    def _answer_of(self, worker: int, group: int) -> tuple[bool, Any]:
        """This worker's answer for ``group``, reading (and keeping) the answers queued before it."""
        while (worker, group) not in self._arrived:
            self._arrived[(worker, self._queued[worker].popleft())] = self.remotes[worker].recv()
        return self._arrived.pop((worker, group))

    def step_group_wait(self, group: int) -> VecEnvStepReturn:
        """The step results of group ``group``'s envs."""
        if not self.in_flight[group]:
            raise RuntimeError(f"group {group} has no step in flight")
        answers = [self._answer_of(worker, group) for worker, _ in self._pieces[group]]
        self.in_flight[group] = False
        return _merge([_raise_for(answer) for answer in answers])

    def reset(self) -> VecEnvObs:
        self._idle("reset()")
        requests: list[dict[int, tuple[list, list]]] = [{} for _ in self.remotes]
        for group, pieces in enumerate(self._pieces):
            for worker, piece in pieces:
                requests[worker][group] = (self._seeds[piece], self._options[piece])
        for remote, request in zip(self.remotes, requests):
            remote.send(("reset", request))
        answers = [_raise_for(remote.recv()) for remote in self.remotes]
        parts = [answers[worker][group] for group, pieces in enumerate(self._pieces) for worker, _ in pieces]
        self.reset_infos = [info for _, infos in parts for info in infos]
        self._reset_seeds()
        self._reset_options()
        return _concat([obs for obs, _ in parts])

    # attributes and methods of the envs -------------------------------------------------------
    def _locate(self, index: int) -> tuple[int, int, int]:
        """(worker, group, index inside that worker's part of the group) of env ``index``."""
        for group, pieces in enumerate(self._pieces):
            for worker, piece in pieces:
                if piece.start <= index < piece.stop:
                    return worker, group, index - piece.start
        raise IndexError(f"env index {index} out of range for {self.num_envs} envs")

    def _call(self, kind: str, name: str | None, args: tuple, kwargs: dict, indices: VecEnvIndices) -> list[Any]:
        """One result per env of ``indices``, in that order."""
        self._idle(kind)
        wanted = list(self._get_indices(indices))
        by_worker: dict[int, list[tuple[int, int]]] = {}
        for index in wanted:
            worker, group, local = self._locate(index)
            by_worker.setdefault(worker, []).append((group, local))
        for worker, targets in by_worker.items():
            self.remotes[worker].send(("call", (kind, name, args, kwargs, targets)))
        answers = {worker: self.remotes[worker].recv() for worker in by_worker}  # all, before raising
        results = {worker: iter(_raise_for(answer)) for worker, answer in answers.items()}
        return [next(results[self._locate(index)[0]]) for index in wanted]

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
        self._idle("render()")
        for remote in self.remotes:
            remote.send(("render", None))
        answers = [_raise_for(remote.recv()) for remote in self.remotes]
        images = []
        for group, pieces in enumerate(self._pieces):
            for worker, _ in pieces:
                images.extend(answers[worker][group])
        return images

    def close(self) -> None:
        if self.closed:
            return
        for worker, remote in enumerate(self.remotes):
            for _ in self._queued[worker]:
                remote.recv()  # steps in flight; their results or errors no longer matter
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

    Only a :class:`BatchedSubprocVecEnv` with several groups, bare or inside a
    :class:`GroupedVecNormalize`, qualifies: any other wrapper would be bypassed by a group step.
    """
    inner = env.venv if isinstance(env, GroupedVecNormalize) else env
    if type(inner) is BatchedSubprocVecEnv and inner.n_groups > 1:
        return list(inner.slices)
    return None


def batched_layout(overlap: bool, cores: int | None = None) -> dict[str, int]:
    """``BatchedSubprocVecEnv`` keywords for this machine's cores.

    :param overlap: for an overlapped rollout (RPMAT): ``cores - 1`` workers and two groups, so
        that the workers and the acting main process each have a core; otherwise one worker per
        core and one group (plain PPO steps all envs at once)
    """
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if overlap:
        return {"n_workers": max(1, cores - 1), "n_groups": 2}
    return {"n_workers": cores, "n_groups": 1}
