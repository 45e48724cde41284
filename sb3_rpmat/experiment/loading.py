"""Loading a run folder or checkpoint back, evaluating it and recording a video."""

from __future__ import annotations

import os
import sys
import zipfile
from collections.abc import Mapping
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv

from sb3_rpmat.experiment.errors import ExperimentError
from sb3_rpmat.experiment.progress import Progress
from sb3_rpmat.experiment.runs import latest_checkpoint, read_config, vecnormalize_path
from sb3_rpmat.experiment.vec_env import make_env
from sb3_rpmat.presets import get_spec

#: info keys reported as an env metric by :func:`evaluate` (read at the end of each episode)
METRIC_KEYS = ("won", "score", "goal")


# ---------------------------------------------------------------------------------- loading
def _load_zip(cls: type[BaseAlgorithm], path: Path, device: str) -> BaseAlgorithm:
    if not path.is_file():
        raise ExperimentError(f"checkpoint {path} not found")
    if not zipfile.is_zipfile(path):
        raise ExperimentError(f"{path} is not a model zip (corrupt or another kind of file)")
    try:
        return cls.load(str(path), device=device)
    except Exception as exc:
        raise ExperimentError(f"cannot load {path}: {type(exc).__name__}: {exc}".splitlines()[0]) from None


def check_spaces(model: BaseAlgorithm, venv: VecEnv, where: str) -> None:
    """Name both spaces when a checkpoint does not fit the env."""
    def shapes(space: Any) -> str:
        if hasattr(space, "spaces"):
            return "{" + ", ".join(f"{k}: {tuple(s.shape)}" for k, s in space.spaces.items()) + "}"
        return f"{type(space).__name__}{tuple(space.shape)}"

    for what, mine, theirs in (("observation", model.observation_space, venv.observation_space),
                               ("action", model.action_space, venv.action_space)):
        if shapes(mine) != shapes(theirs) or type(mine) is not type(theirs):
            raise ExperimentError(
                f"{what} space mismatch: the checkpoint expects {shapes(mine)}, {where} gives {shapes(theirs)} "
                "(pass the env it was trained on with --env/--env-kwargs)"
            )


def load_for_training(algo: str, checkpoint: Path, device: str = "auto") -> BaseAlgorithm:
    """Load a checkpoint with the preset's own class (``RPMAT.load``: ``PPO.load`` would train plain PPO)."""
    return _load_zip(get_spec(algo).algo_class, Path(checkpoint), device)


@dataclass
class LoadedRun:
    """A checkpoint and what is needed to rebuild its env."""

    model: BaseAlgorithm
    checkpoint: Path
    env: str
    env_kwargs: dict[str, Any]
    algo: str | None
    stats_path: Path | None
    config: dict[str, Any] = field(default_factory=dict)

    def make_env(self, n_envs: int = 1, seed: int | None = 0, render_mode: str | None = None) -> VecEnv:
        """Evaluation env: frozen statistics, raw rewards; the spaces are checked against the model."""
        venv = make_env(self.env, self.env_kwargs, n_envs, seed, stats_path=self.stats_path, training=False,
                        render_mode=render_mode)
        check_spaces(self.model, venv, f"env {self.env!r} {self.env_kwargs or ''}".rstrip())
        return venv


def load_run(
    path: str | Path,
    which: str = "final",
    env: str | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    device: str = "cpu",
) -> LoadedRun:
    """Load a run folder or a zip for acting, with ``PPO.load`` (any algorithm of ours).

    :param path: a run folder made by train.py, or a model zip (inside one, or with ``env``)
    :param which: in a run folder, ``"final"`` (``<env>.zip``, else the latest checkpoint),
        ``"best"`` (``best_model.zip``) or ``"last"`` (the latest checkpoint)
    :param env: env name, overriding the run's (needed for a zip outside a run folder)
    :param env_kwargs: env keywords, over the run's (when ``env`` is the run's env)
    """
    path = Path(path)
    if not path.exists():
        raise ExperimentError(f"{path} not found")
    run_dir = path if path.is_dir() else path.parent
    config = read_config(run_dir) if (run_dir / "config.yml").is_file() or path.is_dir() else {}
    if config.get("algo") is not None:
        get_spec(config["algo"])
    env_name = env or config.get("env")
    if env_name is None:
        raise ExperimentError(f"{path} is not inside a run folder: pass --env NAME (and --env-kwargs)")
    if path.is_dir():
        candidates = {"final": run_dir / f"{config['env']}.zip", "best": run_dir / "best_model.zip"}
        if which not in ("final", "best", "last"):
            raise ExperimentError(f"which must be final, best or last, got {which!r}")
        checkpoint = candidates.get(which)
        if checkpoint is None or (which == "final" and not checkpoint.is_file()):
            checkpoint = latest_checkpoint(run_dir) or checkpoint
        if checkpoint is None or not checkpoint.is_file():
            raise ExperimentError(f"{run_dir} holds no {which} model (nothing trained or saved yet)")
    else:
        checkpoint = path
    model = _load_zip(PPO, checkpoint, device)
    found = [p for p in (vecnormalize_path(checkpoint), run_dir / "vecnormalize.pkl") if p.is_file()]
    stats = found[0] if found else None
    if stats is None and config.get("hyperparams", {}).get("normalize"):
        raise ExperimentError(f"{checkpoint} was trained on normalised observations but no statistics were found")
    same_env = env_name == config.get("env")  # another env does not inherit the run's env keywords
    kwargs = dict(config.get("env_kwargs") or {} if same_env else {}, **dict(env_kwargs or {}))
    return LoadedRun(model, checkpoint, env_name, kwargs, config.get("algo"), stats, config)


# ------------------------------------------------------------------------------- evaluation
def evaluate(model: BaseAlgorithm, venv: VecEnv, n_episodes: int = 32, deterministic: bool = True,
             progress: bool = False) -> dict[str, Any]:
    """Episode returns, lengths and the env's own metrics (info keys :data:`METRIC_KEYS`).

    :param progress: show the episodes done out of ``n_episodes`` (:class:`~sb3_rpmat.experiment.progress.Progress`)
    :return: ``{"returns": array, "lengths": array, "metrics": {key: array}}``
    """
    metrics: dict[str, list[float]] = {}
    returns_so_far: list[float] = []
    bar = Progress(n_episodes, "episodes", desc="evaluation") if progress else None

    def record(locals_: dict[str, Any], _globals: dict[str, Any]) -> None:
        info = locals_["info"]
        if locals_["done"] and "episode" in info:
            for key in METRIC_KEYS:
                if key in info:
                    metrics.setdefault(key, []).append(float(info[key]))
            if bar is not None:
                returns_so_far.append(float(info["episode"]["r"]))
                bar.update(1, {"return": float(np.mean(returns_so_far))})

    try:
        with fixed_weights(model):
            returns, lengths = evaluate_policy(model, venv, n_eval_episodes=n_episodes, deterministic=deterministic,
                                               return_episode_rewards=True, callback=record)
    finally:
        if bar is not None:
            bar.close()
    return {"returns": np.asarray(returns, dtype=float), "lengths": np.asarray(lengths, dtype=int),
            "metrics": {k: np.asarray(v) for k, v in metrics.items()}}


def fixed_weights(model: BaseAlgorithm) -> AbstractContextManager[None]:
    """The policy's promise that its weights stay fixed (evaluation): a transformer policy's cached
    decoding then folds its weights once instead of at every step; other policies: nothing."""
    promise = getattr(getattr(model.policy, "decoder", None), "fixed_weights", None)
    return promise() if promise is not None else nullcontext()


def record_video(run: LoadedRun, path: Path, max_frames: int = 1000, deterministic: bool = True,
                 seed: int = 0) -> int:
    """Render one episode (at most ``max_frames`` frames) to ``path`` (.mp4 needs imageio-ffmpeg; .gif Pillow).

    :return: the number of frames written
    """
    try:
        import imageio.v2 as imageio
    except ImportError:
        raise ExperimentError("--video needs the imageio package (pip install imageio imageio-ffmpeg)") from None
    suffix = Path(path).suffix.lower()
    if suffix != ".gif":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ExperimentError(f"writing {suffix or 'video'} files needs the imageio-ffmpeg package "
                                  "(pip install imageio-ffmpeg); or give a .gif path") from None
    if sys.platform.startswith("linux"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless MuJoCo rendering (read when the renderer starts)
    try:
        venv = run.make_env(n_envs=1, seed=seed, render_mode="rgb_array")
    except ExperimentError as exc:
        raise ExperimentError(f"env {run.env!r} cannot render: {exc}") from None
    fps = int(venv.get_attr("metadata")[0].get("render_fps", 30))
    options = {"duration": 1000 / fps, "loop": 0} if suffix == ".gif" else {"fps": fps}
    obs, state, start = venv.reset(), None, np.ones(1, dtype=bool)
    frames = 0
    with imageio.get_writer(str(path), **options) as writer, fixed_weights(run.model):
        while frames < max_frames:
            frame = venv.get_images()[0]
            if frame is None:
                raise ExperimentError(f"env {run.env!r} returned no frame (render_mode='rgb_array' unsupported)")
            writer.append_data(np.asarray(frame))  # type: ignore[attr-defined]
            frames += 1
            action, state = run.model.predict(obs, state=state, episode_start=start,  # type: ignore[arg-type]
                                              deterministic=deterministic)
            obs, _, start, _ = venv.step(action)
            if start[0]:
                break
    venv.close()
    return frames
