"""Training callbacks: checkpoints, evaluation, Ctrl-C / SIGTERM handling, and saving a model.

Every file a run writes while it trains is written to a temporary file in the run folder and
renamed over its name (:func:`~sb3_rpmat.experiment.runs.atomic_write`), statistics before the
model: a run killed at any moment (``SIGKILL``, out of memory, a preempted machine) leaves its
newest checkpoint either complete or absent, never half-written.
"""

from __future__ import annotations

import os
import signal
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, EvalCallback
from stable_baselines3.common.vec_env import VecEnv

from sb3_rpmat.experiment.runs import (
    CHECKPOINT_RE,
    atomic_write,
    remove_checkpoint,
    vecnormalize_path,
)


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


class PeriodicCheckpoint(BaseCallback):
    """``rl_model_<N>_steps.zip`` (+ statistics) every ``save_freq`` calls, written atomically (:func:`save_model`)."""

    def __init__(self, save_freq: int, run_dir: Path) -> None:
        super().__init__()
        self.save_freq, self.run_dir = save_freq, Path(run_dir)

    def _on_step(self) -> bool:
        if self.n_calls % self.save_freq == 0:
            save_checkpoint(self.model, self.run_dir)
        return True


class SaveLatest(BaseCallback):
    """After each evaluation: publish ``evaluations.npz``, then save the latest state as a checkpoint.

    The order keeps a kill at any moment harmless: the evaluations file never lacks the step of the
    newest checkpoint, and the evaluations past it are dropped on resume (:func:`make_callbacks`).
    The previous latest checkpoint is removed once the new one is complete, unless it is a periodic one.
    """

    def __init__(self, run_dir: Path, partial: Path, save_freq: int) -> None:
        super().__init__()
        self.run_dir, self.partial, self.save_freq = Path(run_dir), partial, save_freq
        self.previous: Path | None = None

    def _on_step(self) -> bool:
        if self.partial.is_file():
            os.replace(self.partial, self.run_dir / "evaluations.npz")
        path = save_checkpoint(self.model, self.run_dir)
        if self.previous != path:
            self.discard()
        self.previous = path
        return True

    def discard(self) -> None:
        """Remove the latest checkpoint unless it is a periodic one (the run's final model supersedes it)."""
        if self.previous is not None:
            steps = int(CHECKPOINT_RE.match(self.previous.name)["steps"])  # type: ignore[index]
            if self.save_freq <= 0 or steps % self.save_freq:
                remove_checkpoint(self.previous)
            self.previous = None


class RunEvalCallback(EvalCallback):
    """``EvalCallback`` whose files are all written atomically: ``evaluations.npz`` (through
    :class:`SaveLatest`), ``best_model.zip`` and its statistics; each evaluation also saves the latest state."""

    def __init__(self, eval_env: VecEnv, run_dir: Path, eval_episodes: int, eval_freq: int, save_freq: int,
                 verbose: int, after_eval: BaseCallback | None) -> None:
        run_dir = Path(run_dir)
        partial = run_dir / ".evaluations.partial.npz"
        latest = SaveLatest(run_dir, partial, save_freq)
        super().__init__(
            eval_env, n_eval_episodes=eval_episodes, eval_freq=eval_freq, log_path=str(run_dir),
            best_model_save_path=None, deterministic=True, verbose=verbose,
            callback_on_new_best=_SaveBest(run_dir),
            callback_after_eval=CallbackList([latest] + ([after_eval] if after_eval is not None else [])),
        )
        self.log_path = str(partial)  # np.savez writes here; SaveLatest renames it to evaluations.npz
        self.latest = latest

    def _init_callback(self) -> None:
        # training in worker processes (subproc, batched) and evaluating in one process is this
        # project's layout, not a mistake: SB3's "not of the same type" warning says nothing here
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Training and eval env are not of the same type")
            super()._init_callback()


class _SaveBest(BaseCallback):
    """``best_model.zip`` and ``best_model_vecnormalize.pkl``, written atomically."""

    def __init__(self, run_dir: Path) -> None:
        super().__init__()
        self.run_dir = run_dir

    def _on_step(self) -> bool:
        save_model(self.model, self.run_dir / "best_model.zip")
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
    """Continue ``evaluations.npz`` (and the best score) from an earlier part of the run, dropping the
    evaluations past ``up_to`` (made after the checkpoint being resumed) from the file at once."""
    if not path.is_file():
        return
    with np.load(path) as data:
        keep = [i for i, t in enumerate(data["timesteps"]) if t <= up_to]
        dropped = len(data["timesteps"]) - len(keep)
        callback.evaluations_timesteps = [int(data["timesteps"][i]) for i in keep]
        callback.evaluations_results = [list(data["results"][i]) for i in keep]
        callback.evaluations_length = [list(data["ep_lengths"][i]) for i in keep]
        if "successes" in data.files:
            callback.evaluations_successes = [list(data["successes"][i]) for i in keep]
    if dropped:
        successes = {"successes": callback.evaluations_successes} if callback.evaluations_successes else {}

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as fh:
                np.savez(fh, timesteps=callback.evaluations_timesteps, results=callback.evaluations_results,
                         ep_lengths=callback.evaluations_length, **successes)  # type: ignore[arg-type]

        atomic_write(path, write)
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
    resumed_from: Path | None = None,
) -> tuple[CallbackList, InterruptCallback, EvalCallback | None]:
    """Checkpoints, evaluation and interrupt handling; frequencies are in env steps (divided by ``n_envs``).

    Every evaluation also saves the latest state (:class:`SaveLatest`), so that a run killed without
    warning resumes from its last evaluation.

    :param resume_at: ``num_timesteps`` of the model being resumed: earlier evaluations are kept, later
        ones dropped, and checkpoints and evaluations stay on the run's own grid (multiples of their
        frequency), as if it had not stopped
    :param verbose: 1 prints each evaluation
    :param hooks: the interrupt callback and the after-evaluation callback to use (:class:`RunHooks`)
    :param resumed_from: the checkpoint being resumed: unless it is a periodic one, the next
        evaluation's checkpoint replaces it (the run goes on from it, it holds nothing the run will lack)
    :return: the list to pass to ``learn``, the interrupt callback, the eval callback (or ``None``)
    """
    hooks = hooks or RunHooks()
    interrupt = hooks.interrupt()
    callbacks: list[BaseCallback] = [interrupt]
    save_calls = max(save_freq // n_envs, 1) if save_freq > 0 else 0
    if save_calls:
        callbacks.append(PeriodicCheckpoint(save_calls, run_dir))
    eval_callback = None
    if eval_env is not None and eval_freq > 0:
        eval_callback = RunEvalCallback(eval_env, run_dir, eval_episodes, max(eval_freq // n_envs, 1),
                                        save_calls * n_envs, verbose, hooks.after_eval())
        if resume_at is not None:
            _restore_evaluations(eval_callback, run_dir / "evaluations.npz", resume_at)
        if resumed_from is not None and CHECKPOINT_RE.match(Path(resumed_from).name):
            eval_callback.latest.previous = Path(resumed_from)  # discarded (unless periodic) once superseded
        callbacks.append(eval_callback)
    if resume_at is not None:  # SB3 counts its frequencies in calls from the start of learn()
        for callback in callbacks:
            callback.n_calls = resume_at // n_envs
    return CallbackList(callbacks), interrupt, eval_callback


def save_model(model: BaseAlgorithm, path: Path) -> Path:
    """Save ``model`` and, when it trains on normalised envs, the statistics at :func:`vecnormalize_path`.

    Both are written atomically, the statistics first: a model file on disk always has its statistics.
    """
    path = Path(path)
    vec_normalize = model.get_vec_normalize_env()
    if vec_normalize is not None:
        atomic_write(vecnormalize_path(path), lambda tmp: vec_normalize.save(str(tmp)))
    atomic_write(path, lambda tmp: model.save(tmp))
    return path


def save_checkpoint(model: BaseAlgorithm, run_dir: Path) -> Path:
    """``rl_model_<num_timesteps>_steps.zip`` (+ statistics), named like the periodic checkpoints."""
    return save_model(model, Path(run_dir) / f"rl_model_{model.num_timesteps}_steps.zip")
