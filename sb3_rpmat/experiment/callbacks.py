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
from stable_baselines3.common.evaluation import evaluate_policy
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


#: the arrays of ``evaluations.npz`` that :class:`SampledEvaluation` adds (those of ``results``,
#: ``ep_lengths`` and ``successes`` with sampled actions)
SAMPLED_ARRAYS = ("sampled_results", "sampled_ep_lengths", "sampled_successes")


class SampledEvaluation(BaseCallback):
    """After each greedy evaluation, as many episodes with sampled actions (and a sampled order):
    ``sampled_results``, ``sampled_ep_lengths`` and, where the env reports a win or score,
    ``sampled_successes`` in ``evaluations.npz``, one row per evaluation like the greedy arrays.

    A greedy policy can hide what a stochastic one does: on GRF a policy that scores in a third of
    its sampled episodes can score in none of its greedy ones (the argmax keeps the ball without
    shooting). The greedy arrays stay the run's score; these sit beside them.
    """

    def __init__(self, eval_env: VecEnv, partial: Path, episodes: int) -> None:
        super().__init__()
        self.eval_env, self.partial, self.episodes = eval_env, Path(partial), episodes
        self.history: dict[str, list[list[float]]] = {key: [] for key in SAMPLED_ARRAYS}

    def restore(self, kept: dict[str, np.ndarray]) -> None:
        """Continue from an earlier part of the run: its sampled arrays, cut to the evaluations kept."""
        for key, rows in kept.items():
            self.history[key] = [list(row) for row in rows]

    def _on_step(self) -> bool:
        successes: list[float] = []

        def on_step(locals_: dict[str, Any], _globals: dict[str, Any]) -> None:
            if locals_["done"] and locals_["info"].get("is_success") is not None:
                successes.append(float(locals_["info"]["is_success"]))

        returns, lengths = evaluate_policy(self.model, self.eval_env, n_eval_episodes=self.episodes,
                                           deterministic=False, return_episode_rewards=True, callback=on_step)
        self.history["sampled_results"].append(list(map(float, returns)))  # type: ignore[arg-type]
        self.history["sampled_ep_lengths"].append(list(map(float, lengths)))  # type: ignore[arg-type]
        self.logger.record("eval/sampled_mean_reward", float(np.mean(returns)))
        if successes:
            self.history["sampled_successes"].append(successes)
            self.logger.record("eval/sampled_success_rate", float(np.mean(successes)))
        if self.partial.is_file():  # EvalCallback's file of this evaluation, not yet published
            with np.load(self.partial) as data:
                arrays = {key: data[key] for key in data.files}
            arrays.update({key: np.asarray(rows) for key, rows in self.history.items() if rows})

            def write(tmp: Path) -> None:
                with open(tmp, "wb") as fh:
                    np.savez(fh, **arrays)

            atomic_write(self.partial, write)
        return True

    def last(self) -> tuple[float, float | None] | None:
        """The latest sampled evaluation's mean return and success rate (``None`` if none yet)."""
        if not self.history["sampled_results"]:
            return None
        rate = self.history["sampled_successes"]
        return float(np.mean(self.history["sampled_results"][-1])), float(np.mean(rate[-1])) if rate else None


class RunEvalCallback(EvalCallback):
    """``EvalCallback`` whose files are all written atomically: ``evaluations.npz`` (through
    :class:`SaveLatest`), ``best_model.zip`` and its statistics; each evaluation also saves the latest state.

    :param sampled: after each greedy evaluation, as many episodes with sampled actions (:class:`SampledEvaluation`)
    """

    def __init__(self, eval_env: VecEnv, run_dir: Path, eval_episodes: int, eval_freq: int, save_freq: int,
                 verbose: int, after_eval: BaseCallback | None, sampled: bool = False) -> None:
        run_dir = Path(run_dir)
        partial = run_dir / ".evaluations.partial.npz"
        latest = SaveLatest(run_dir, partial, save_freq)
        self.sampled = SampledEvaluation(eval_env, partial, eval_episodes) if sampled else None
        first = [self.sampled] if self.sampled is not None else []
        super().__init__(
            eval_env, n_eval_episodes=eval_episodes, eval_freq=eval_freq, log_path=str(run_dir),
            best_model_save_path=None, deterministic=True, verbose=verbose,
            callback_on_new_best=_SaveBest(run_dir),
            callback_after_eval=CallbackList(first + [latest] + ([after_eval] if after_eval is not None else [])),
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


def _restore_evaluations(callback: RunEvalCallback, path: Path, up_to: int) -> None:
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
        kept = {key: data[key][keep] for key in SAMPLED_ARRAYS
                if key in data.files and len(data[key]) == len(data["timesteps"])}
    if callback.sampled is not None:
        callback.sampled.restore(kept)
    if dropped:
        successes = {"successes": callback.evaluations_successes} if callback.evaluations_successes else {}

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as fh:
                np.savez(fh, timesteps=callback.evaluations_timesteps, results=callback.evaluations_results,
                         ep_lengths=callback.evaluations_length, **successes, **kept)  # type: ignore[arg-type]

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
    eval_sampled: bool = False,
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
    :param eval_sampled: each evaluation also plays its episodes with sampled actions (:class:`SampledEvaluation`)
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
                                        save_calls * n_envs, verbose, hooks.after_eval(), sampled=eval_sampled)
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
