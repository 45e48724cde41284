"""The vectorised joint env: Monitor, success info and id-preserving normalisation."""

from __future__ import annotations

import multiprocessing
import signal
from collections.abc import Mapping
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecNormalize

import envs
from envs.monitor import run_clock_start
from sb3_rpmat.common.batched_subproc import BatchedSubprocVecEnv, GroupedVecNormalize, batched_layout
from sb3_rpmat.experiment.errors import ExperimentError

#: the first of these info keys becomes ``info["is_success"]``, which EvalCallback saves as ``successes``
SUCCESS_KEYS = ("won", "score")
#: what ``successes`` measure, by the registry extra of the env: SMAX's win rate, GRF's score rate
SUCCESS_LABELS = {"smax": "win rate", "football": "score rate"}
#: ``--vec-env`` choices: one process (dummy), one process per env (SB3's subproc), or worker
#: processes holding several envs each (batched, :class:`BatchedSubprocVecEnv`; laid out by
#: :func:`~sb3_rpmat.common.batched_subproc.batched_layout` for an overlapped rollout or not)
VEC_ENVS: dict[str, type[VecEnv]] = {"dummy": DummyVecEnv, "subproc": SubprocVecEnv, "batched": BatchedSubprocVecEnv}
#: every ``--vec-env`` choice: those of :data:`VEC_ENVS`, ``jax`` (SMAX only: all battles in one batched JAX
#: state, :class:`envs.smax_vec.SMAXVecEnv`) and ``auto`` (:func:`resolve_vec_env`: ``jax`` for ``smax_*``,
#: ``subproc`` for ``grf_*``, else ``dummy``)
VEC_ENV_CHOICES = ("auto", *VEC_ENVS, "jax")


class JointVecNormalize(GroupedVecNormalize):
    """``VecNormalize`` for the joint env: ``obs`` and ``state`` are normalised, the one-hot agent ids are not.

    The joint env ends every agent's ``obs`` row with its one-hot id. ``VecNormalize`` keeps
    per-agent, per-feature statistics, so an id column has zero variance and would be normalised
    to 0 for every agent, erasing who is who. This class puts the ids back after normalising.
    """

    def __init__(self, venv: VecEnv, norm_obs_keys: list[str] | None = None, **kwargs: Any) -> None:
        super().__init__(venv, norm_obs_keys=norm_obs_keys or ["obs", "state"], **kwargs)

    def _keep_ids(self, new: Any, old: Any) -> Any:
        if self.norm_obs and isinstance(old, dict) and "obs" in (self.norm_obs_keys or ()):
            n_agents = old["obs"].shape[-2]
            new["obs"][..., -n_agents:] = old["obs"][..., -n_agents:]
        return new

    def normalize_obs(self, obs: Any) -> Any:
        return self._keep_ids(super().normalize_obs(obs), obs)

    def unnormalize_obs(self, obs: Any) -> Any:
        return self._keep_ids(super().unnormalize_obs(obs), obs)


class SuccessInfo(gymnasium.Wrapper):
    """Copy the env's own episode metric (SMAX ``won``, GRF ``score``) to ``info["is_success"]``.

    ``EvalCallback`` then stores it in ``evaluations.npz`` as ``successes`` (win / score rate per
    evaluation), which the report can compare instead of returns.
    """

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if "is_success" not in info:
            key = next((k for k in SUCCESS_KEYS if k in info), None)
            if key is not None:
                info["is_success"] = float(info[key])
        return obs, reward, terminated, truncated, info


def success_label(name: str) -> str:
    """What the ``successes`` of the env ``name`` measure (``"win rate"`` for SMAX, ``"score rate"`` for GRF)."""
    try:
        extra = envs.get_entry(name).extra
    except KeyError:
        extra = None
    return SUCCESS_LABELS.get(extra or "", "success rate")


def _make_env(name: str, env_kwargs: Mapping[str, Any]) -> gymnasium.Env:
    """Env factory run inside each worker; subprocess workers ignore Ctrl-C (the main process saves)."""
    if multiprocessing.parent_process() is not None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    return SuccessInfo(envs.make_env(name, **env_kwargs))


def _continue_clock(env: gymnasium.Env) -> gymnasium.Env:
    """``make_vec_env``'s ``wrapper_class`` on resume, so ``env`` is the Monitor it just made: it takes
    its file's ``t_start`` (no new wrapper layer: ``env`` is returned as it is)."""
    if isinstance(env, Monitor) and env.results_writer is not None:
        start = run_clock_start(env.results_writer.file_handler.name)
        if start is not None:
            env.t_start = start
    return env


def check_env_name(name: str, env_kwargs: Mapping[str, Any], render_mode: str | None = None) -> None:
    """Build the env once so that a bad name, keyword or missing extra fails with one line."""
    kwargs = dict(env_kwargs, **({"render_mode": render_mode} if render_mode else {}))
    try:
        envs.make_env(name, **kwargs).close()
    except (envs.UnknownEnvError, envs.MissingExtraError, TypeError, ValueError) as exc:
        raise ExperimentError(str(exc)) from None


def resolve_vec_env(name: str, vec_env: str, n_envs: int = 2) -> str:
    """The vectorised env that ``vec_env`` means for ``name``.

    ``auto`` becomes ``jax`` for SMAX (every battle in one JAX state), ``subproc`` for Google Research
    Football when there are several envs (its simulator is the rollout's cost, so a process per env
    lets the envs step on every core; ``benchmarks/grf_throughput.py`` measures it), else ``dummy``.

    :param name: a registered env name
    :param vec_env: one of :data:`VEC_ENV_CHOICES`
    :param n_envs: how many envs it holds (one GRF env stays in the process: ``dummy``)
    :return: ``"jax"`` or a key of :data:`VEC_ENVS`
    """
    if vec_env not in VEC_ENV_CHOICES:
        raise ExperimentError(f"--vec-env must be one of {', '.join(VEC_ENV_CHOICES)}, got {vec_env!r}")
    factory = envs.get_entry(name).factory
    smax = factory == "envs.smax:make_smax"
    if vec_env == "auto":
        if smax:
            return "jax"
        return "subproc" if factory == "envs.football:make_grf" and n_envs > 1 else "dummy"
    if vec_env == "jax" and not smax:
        raise ExperimentError(f"--vec-env jax steps SMAX envs (smax_*) only, not {name!r}: use dummy, subproc "
                              "or batched")
    return vec_env


def make_env(
    name: str,
    env_kwargs: Mapping[str, Any] | None = None,
    n_envs: int = 1,
    seed: int | None = None,
    vec_env: str = "auto",
    monitor_dir: Path | None = None,
    append_monitor: bool = False,
    normalize: bool = False,
    normalize_kwargs: Mapping[str, Any] | None = None,
    stats_path: Path | None = None,
    training: bool = True,
    render_mode: str | None = None,
    overlap: bool = False,
) -> VecEnv:
    """The vectorised joint env: Monitor per env, then :class:`JointVecNormalize` if asked.

    :param name: a registered env name
    :param env_kwargs: keyword arguments for :func:`envs.make_env`
    :param n_envs: number of parallel envs
    :param seed: env ``i`` is seeded with ``seed + i``
    :param vec_env: ``"auto"``, ``"dummy"``, ``"subproc"``, ``"batched"`` or ``"jax"`` (:data:`VEC_ENV_CHOICES`;
        ``auto``: see :func:`resolve_vec_env`)
    :param monitor_dir: folder for ``<i>.monitor.csv`` (``None``: Monitor without a file)
    :param append_monitor: append to existing monitor files (resuming)
    :param normalize: wrap in :class:`JointVecNormalize`
    :param normalize_kwargs: extra ``VecNormalize`` keywords (``norm_reward``, ``clip_obs``, ...)
    :param stats_path: load the normalisation statistics from this file (implies ``normalize``)
    :param training: ``False`` freezes the statistics and reports raw rewards (evaluation)
    :param render_mode: passed to the env (``"rgb_array"`` for videos)
    :param overlap: with ``vec_env="batched"``: lay the workers out for RPMAT's overlapped rollout
        (``cores - 1`` workers, two env groups) instead of one worker per core
    """
    if vec_env not in VEC_ENV_CHOICES:
        raise ExperimentError(f"--vec-env must be one of {', '.join(VEC_ENV_CHOICES)}, got {vec_env!r}")
    kwargs = dict(env_kwargs or {}, **({"render_mode": render_mode} if render_mode else {}))
    check_env_name(name, kwargs)
    vec_env = resolve_vec_env(name, vec_env, n_envs)
    venv: VecEnv
    if vec_env == "jax":  # the same infos as Monitor(SuccessInfo(env)) under DummyVecEnv
        from envs.smax_vec import SMAXVecEnv

        venv = SMAXVecEnv(name, n_envs, monitor_dir=monitor_dir, append_monitor=append_monitor, **kwargs)
        venv.seed(seed)
    else:
        venv = make_vec_env(
            partial(_make_env, name, kwargs), n_envs=n_envs, seed=seed,
            vec_env_cls=VEC_ENVS[vec_env],  # type: ignore[arg-type]  # any VecEnv(env_fns) class works
            vec_env_kwargs=batched_layout(overlap) if vec_env == "batched" else None,
            monitor_dir=None if monitor_dir is None else str(monitor_dir),
            monitor_kwargs={"override_existing": not append_monitor},
            wrapper_class=_continue_clock if append_monitor and monitor_dir is not None else None,
        )
    if stats_path is not None:
        try:
            venv = VecNormalize.load(str(stats_path), venv)
        except Exception as exc:  # a stale or foreign pickle: say which file
            raise ExperimentError(f"cannot load normalisation statistics {stats_path}: {exc}") from None
    elif normalize:
        venv = JointVecNormalize(venv, **dict(normalize_kwargs or {}))
    if isinstance(venv, VecNormalize):
        venv.training = training
        if not training:
            venv.norm_reward = False
    return venv
