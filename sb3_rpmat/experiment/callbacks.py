"""Training callbacks: checkpoints, evaluation, Ctrl-C / SIGTERM handling, and saving a model."""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback, EvalCallback
from stable_baselines3.common.vec_env import VecEnv

from sb3_rpmat.experiment.runs import vecnormalize_path


class InterruptCallback(BaseCallback):
    """Turn Ctrl-C / SIGTERM into a clean stop: ``learn`` returns after the current env step.

    A second Ctrl-C raises ``KeyboardInterrupt`` at once (nothing is saved then).
    """

    def __init__(self) -> None:
        super().__init__()
        self.requested: int | None = None  # the signal number, once one arrived
        self._previous: dict[int, Any] = {}

    def request_stop(self, signum: int, frame: Any = None) -> None:
        """Signal handler; also callable directly."""
        self.requested = signum
        signal.signal(signal.SIGINT, signal.default_int_handler)
        print(f"\n{signal.Signals(signum).name}: stopping after this step to save a checkpoint "
              "(Ctrl-C again to quit without saving)", flush=True)

    def _on_training_start(self) -> None:
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous[signum] = signal.signal(signum, self.request_stop)

    def _on_training_end(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()

    def _on_step(self) -> bool:
        return self.requested is None


class SaveVecNormalizeCallback(BaseCallback):
    """Save the training env's normalisation statistics next to a new ``best_model.zip``."""

    def __init__(self, path: Path) -> None:
        super().__init__()
        self.path = path

    def _on_step(self) -> bool:
        vec_normalize = self.model.get_vec_normalize_env()
        if vec_normalize is not None:
            vec_normalize.save(str(self.path))
        return True


class RunHooks:
    """What a caller of ``train.py``'s ``run`` other than its command line adds to a run (a sweep trial).

    The defaults change nothing; a subclass can learn the run folder, replace the interrupt
    callback (e.g. to stop on a request that is not a signal) and act after every evaluation.
    """

    def on_run_dir(self, run_dir: Path) -> None:
        """Called once the run folder exists (new or resumed), before anything is built or trained."""

    def interrupt(self) -> InterruptCallback:
        """The callback whose ``requested`` makes ``run`` stop and save a checkpoint."""
        return InterruptCallback()

    def after_eval(self) -> BaseCallback | None:
        """Run after every evaluation (``EvalCallback``'s ``callback_after_eval``; its ``parent`` is the
        ``EvalCallback``, ``evaluations.npz`` is already written)."""
        return None


def _restore_evaluations(callback: EvalCallback, path: Path, up_to: int) -> None:
    """Continue ``evaluations.npz`` (and the best score) from an earlier part of the run."""
    if not path.is_file():
        return
    with np.load(path) as data:
        keep = [i for i, t in enumerate(data["timesteps"]) if t <= up_to]
        callback.evaluations_timesteps = [int(data["timesteps"][i]) for i in keep]
        callback.evaluations_results = [list(data["results"][i]) for i in keep]
        callback.evaluations_length = [list(data["ep_lengths"][i]) for i in keep]
        if "successes" in data.files:
            callback.evaluations_successes = [list(data["successes"][i]) for i in keep]
    if callback.evaluations_results:
        callback.best_mean_reward = float(max(np.mean(r) for r in callback.evaluations_results))


def make_callbacks(
    run_dir: Path,
    n_envs: int,
    eval_env: VecEnv | None,
    eval_freq: int,
    eval_episodes: int,
    save_freq: int,
    resume_at: int | None = None,
    verbose: int = 1,
    hooks: RunHooks | None = None,
) -> tuple[CallbackList, InterruptCallback, EvalCallback | None]:
    """Checkpoints, evaluation and interrupt handling; frequencies are in env steps (divided by ``n_envs``).

    :param resume_at: ``num_timesteps`` of the model being resumed: earlier evaluations are kept, and
        checkpoints and evaluations stay on the run's own grid (multiples of their frequency), as if
        it had not stopped
    :param verbose: 1 prints each evaluation
    :param hooks: the interrupt callback and the after-evaluation callback to use (:class:`RunHooks`)
    :return: the list to pass to ``learn``, the interrupt callback, the eval callback (or ``None``)
    """
    hooks = hooks or RunHooks()
    interrupt = hooks.interrupt()
    callbacks: list[BaseCallback] = [interrupt]
    if save_freq > 0:
        callbacks.append(CheckpointCallback(max(save_freq // n_envs, 1), str(run_dir), "rl_model",
                                            save_vecnormalize=True))
    eval_callback = None
    if eval_env is not None and eval_freq > 0:
        eval_callback = EvalCallback(
            eval_env, n_eval_episodes=eval_episodes, eval_freq=max(eval_freq // n_envs, 1),
            log_path=str(run_dir), best_model_save_path=str(run_dir), deterministic=True, verbose=verbose,
            callback_on_new_best=SaveVecNormalizeCallback(run_dir / "best_model_vecnormalize.pkl"),
            callback_after_eval=hooks.after_eval(),
        )
        if resume_at is not None:
            _restore_evaluations(eval_callback, run_dir / "evaluations.npz", resume_at)
        callbacks.append(eval_callback)
    if resume_at is not None:  # SB3 counts its frequencies in calls from the start of learn()
        for callback in callbacks:
            callback.n_calls = resume_at // n_envs
    return CallbackList(callbacks), interrupt, eval_callback


def save_model(model: BaseAlgorithm, path: Path) -> Path:
    """Save ``model`` and, when it trains on normalised envs, the statistics at :func:`vecnormalize_path`."""
    model.save(str(path))
    vec_normalize = model.get_vec_normalize_env()
    if vec_normalize is not None:
        vec_normalize.save(str(vecnormalize_path(path)))
    return path


def save_checkpoint(model: BaseAlgorithm, run_dir: Path) -> Path:
    """``rl_model_<num_timesteps>_steps.zip`` (+ statistics), named like the periodic checkpoints."""
    return save_model(model, Path(run_dir) / f"rl_model_{model.num_timesteps}_steps.zip")
