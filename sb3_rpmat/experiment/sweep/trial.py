"""One sweep trial inside a Ray Tune worker: ``train.py``'s own ``run(args, argv)``
(:func:`sb3_rpmat.experiment.train.run`, imported from the package, so that a sweep runs from an
installed wheel as from a checkout), with hooks.

A trial is a train.py run, into the same run folder ``<log>/<algo>/<env>_<k>/`` (its
``command.txt`` holds the train.py command that reproduces it). What the hooks add:

- ``sweep.json`` in the run folder: the trial that owns it (``<sweep>/<trial id>``), its status,
  steps and clocks. A restarted trial (its worker died, or the sweep was stopped and run again)
  finds its folder by it and resumes from the newest checkpoint there (``train.py -i``), so it
  keeps its step count;
- after each evaluation: a checkpoint ``rl_model_<N>_steps.zip`` (the trial's previous one is
  removed, periodic ones are kept), then ``tune.report`` of the return, steps, env-steps/s and
  wall time with a Tune checkpoint holding ``sweep.json`` and ``config.yml``;
- a stop request from the driver (Ctrl-C on ``sweep.py``, polled through the
  :class:`SweepControl` actor) in place of a signal, which a worker thread never gets: train.py
  saves its interrupt checkpoint, the trial says so and waits to be stopped (returning would
  mark it finished).

The trial's own output (train.py's lines) goes to ``train.log`` in its Tune trial folder
``<storage>/<sweep>/<trial>/``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import tempfile
import time
from collections.abc import Mapping
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import ray
import torch as th
from ray import tune
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback

from sb3_rpmat.experiment import train
from sb3_rpmat.experiment.callbacks import InterruptCallback, RunHooks, save_checkpoint
from sb3_rpmat.experiment.hyperparams import load_hyperparams, merge
from sb3_rpmat.experiment.runs import CHECKPOINT_RE, latest_checkpoint, read_config, vecnormalize_path
from sb3_rpmat.experiment.sweep.space import to_hyperparams

STATE_FILE = "sweep.json"
POLL_S = 1.0  # how often a training trial asks whether the sweep is stopping


def read_state(run_dir: Path) -> dict[str, Any] | None:
    """What a trial last wrote in ``run_dir``'s state file (status, key, clocks), or ``None`` if unreadable."""
    try:
        state = json.loads((run_dir / STATE_FILE).read_text())
    except (OSError, ValueError):
        return None
    return state if isinstance(state, dict) else None


@dataclass(frozen=True)
class TrialSettings:
    """What every trial of a sweep shares (the train.py flags), sent to the workers.

    :param sweep: the sweep's name (Tune's experiment name)
    :param log_folder: absolute root of the run folders (train.py's ``-f``)
    :param hyperparams: ``--hyperparams`` overrides, parsed
    :param env_kwargs: ``--env-kwargs``, parsed
    :param control: name of the :class:`SweepControl` actor (``None``: no stop requests)
    """

    sweep: str
    log_folder: str
    n_timesteps: int | None = None
    hyperparams: dict[str, Any] = field(default_factory=dict)
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    conf_file: str | None = None
    eval_freq: int | None = None
    eval_episodes: int | None = None
    save_freq: int | None = None
    vec_env: str = "auto"
    threads: int = 1
    device: str = "cpu"
    control: str | None = None


def resolve_hyperparams(settings: TrialSettings, algo: str, env: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """The hyperparameters and env keywords a fresh train.py run with these flags resolves (as its step 1)."""
    hp = merge(load_hyperparams(algo, env, settings.conf_file), settings.hyperparams)
    for key in ("n_timesteps", "eval_freq", "eval_episodes", "save_freq"):
        if getattr(settings, key) is not None:
            hp[key] = getattr(settings, key)
    return hp, merge(hp.pop("env_kwargs", {}) or {}, settings.env_kwargs)


def format_pairs(values: Mapping[str, Any]) -> list[str]:
    """``{"lr": 1e-4, "policy_kwargs": {...}}`` -> ``["lr:0.0001", 'policy_kwargs:{"a": 1}']`` (train.py's syntax)."""
    return [f"{key}:{json.dumps(value)}" for key, value in values.items()]


@ray.remote(num_cpus=0)
class SweepControl:
    """The driver's channel to its trials: a stop request, and which trials started, run and saved."""

    def __init__(self) -> None:
        self._stop = False
        self._started: list[str] = []
        self._running: set[str] = set()
        self._saved: set[str] = set()

    def stop(self) -> None:
        self._stop = True

    def stopping(self) -> bool:
        return self._stop

    def started(self, key: str) -> None:
        self._started.append(key)
        self._running.add(key)

    def ended(self, key: str) -> None:
        self._running.discard(key)

    def saved(self, key: str) -> None:
        self._saved.add(key)

    def status(self) -> dict[str, list[str]]:
        return {"started": list(self._started), "running": sorted(self._running), "saved": sorted(self._saved)}


class _Control:
    """A trial's handle on :class:`SweepControl`; without one (or when it is gone) nothing is ever stopping."""

    def __init__(self, name: str | None) -> None:
        try:
            self.actor = ray.get_actor(name) if name else None
        except ValueError:
            self.actor = None

    def call(self, method: str, *args: Any) -> Any:
        if self.actor is None:
            return None
        try:
            return ray.get(getattr(self.actor, method).remote(*args), timeout=30)
        except Exception:  # the driver went away: carry on, Tune stops the trial if it must
            return None


def _last_evaluation(run_dir: Path) -> tuple[int, float] | None:
    path = run_dir / "evaluations.npz"
    if not path.is_file():
        return None
    with np.load(path) as data:
        if not len(data["timesteps"]):
            return None
        return int(data["timesteps"][-1]), float(np.mean(data["results"][-1]))


def _discard(run_dir: Path) -> None:
    """Remove a trial's run folder that holds nothing trained (no model, no evaluation); else only unmark it."""
    (run_dir / STATE_FILE).unlink(missing_ok=True)
    if not any(run_dir.glob("*.zip")) and not (run_dir / "evaluations.npz").exists():
        shutil.rmtree(run_dir, ignore_errors=True)


def _remove_checkpoint(path: Path) -> None:
    for p in (path, vecnormalize_path(path)):
        p.unlink(missing_ok=True)


class _StopOnRequest(InterruptCallback):
    """Stop when the sweep's driver asks (no signal handlers: a trial runs in a worker thread)."""

    def __init__(self, trial: Trial) -> None:
        super().__init__()
        self.trial = trial
        self._next_poll = 0.0

    def _on_training_start(self) -> None:
        self.trial.learn_started(self.model)

    def _on_training_end(self) -> None:
        pass

    def _on_step(self) -> bool:
        now = time.monotonic()
        if self.requested is None and now >= self._next_poll:
            self._next_poll = now + POLL_S
            if self.trial.control.call("stopping"):
                self.requested = signal.SIGINT
        return self.requested is None


class _ReportEvaluation(BaseCallback):
    """After each evaluation (``parent`` = the EvalCallback): checkpoint, then report to Tune."""

    def __init__(self, trial: Trial) -> None:
        super().__init__()
        self.trial = trial

    def _on_step(self) -> bool:
        evaluation = self.parent
        assert isinstance(evaluation, EvalCallback), "used as EvalCallback's callback_after_eval"
        self.trial.evaluated(self.model, float(evaluation.last_mean_reward), evaluation.eval_env)
        return True


class Trial(RunHooks):
    """One trial: finds or starts its run folder, runs train.py with these hooks, reports to Tune."""

    def __init__(self, config: Mapping[str, Any], settings: TrialSettings, key: str, control: _Control) -> None:
        self.algo, self.env, self.seed = str(config["algo"]), str(config["env"]), int(config["seed"])
        self.sampled: dict[str, Any] = dict(config.get("hp") or {})
        self.settings, self.key, self.control = settings, key, control
        self.run_dir: Path | None = None
        self.state: dict[str, Any] = {}
        self.started = time.monotonic()
        self._base = (0.0, 0, 0.0)  # wall_s, train_steps, train_s of the earlier parts of the run
        self._learn_start = (self.started, 0)
        self._envs: list[Any] = []  # closed if the run does not return (Tune stopped it)

    # ------------------------------------------------------------------ RunHooks
    def on_run_dir(self, run_dir: Path) -> None:
        if self.run_dir != run_dir:  # a new run (a resumed one has its state already)
            self.state = {"key": self.key, "run_dir": str(run_dir), "algo": self.algo, "env": self.env,
                          "seed": self.seed, "wall_s": 0.0, "train_steps": 0, "train_s": 0.0}
        self.run_dir = run_dir
        self._base = (self.state["wall_s"], self.state["train_steps"], self.state["train_s"])
        self._save_state("running")

    def interrupt(self) -> InterruptCallback:
        return _StopOnRequest(self)

    def after_eval(self) -> BaseCallback | None:
        return _ReportEvaluation(self)

    # -------------------------------------------------------------- bookkeeping
    def learn_started(self, model: BaseAlgorithm) -> None:
        self._envs.append(model.get_env())
        self._learn_start = (time.monotonic(), model.num_timesteps)

    def _clocks(self, timesteps: int) -> dict[str, Any]:
        """Steps, env-steps/s (steps trained / time in ``learn``) and wall time, over all parts of the run."""
        now = time.monotonic()
        (wall_s, train_steps, train_s), (start_t, start_steps) = self._base, self._learn_start
        train_steps += timesteps - start_steps
        train_s += now - start_t
        return {"timesteps": int(timesteps), "env_steps_per_s": train_steps / max(train_s, 1e-9),
                "wall_s": wall_s + now - self.started, "train_steps": int(train_steps), "train_s": train_s}

    def _save_state(self, status: str, **values: Any) -> None:
        assert self.run_dir is not None
        self.state.update(values, status=status)
        (self.run_dir / STATE_FILE).write_text(json.dumps(self.state, indent=1))

    def _report(self, metrics: dict[str, Any]) -> None:
        assert self.run_dir is not None
        with tempfile.TemporaryDirectory() as tmp:
            shutil.copy(self.run_dir / STATE_FILE, tmp)
            shutil.copy(self.run_dir / "config.yml", tmp)
            metrics = {**metrics, "run_dir": str(self.run_dir), "pid": os.getpid()}
            tune.report(metrics, checkpoint=tune.Checkpoint.from_directory(tmp))

    def evaluated(self, model: BaseAlgorithm, mean_return: float, eval_env: Any = None) -> None:
        assert self.run_dir is not None
        if eval_env is not None and eval_env not in self._envs:
            self._envs.append(eval_env)
        path = self.run_dir / f"rl_model_{model.num_timesteps}_steps.zip"
        own = None
        if not path.exists():  # a periodic checkpoint at this very step is train.py's, not ours
            save_checkpoint(model, self.run_dir)
            own = path.name
        previous = self.state.get("own_checkpoint")
        if previous and previous != own:
            _remove_checkpoint(self.run_dir / previous)
        clocks = self._clocks(model.num_timesteps)
        self._save_state("running", own_checkpoint=own, eval_return=mean_return, **clocks)
        self._report({"eval_return": mean_return, "finished": False, **clocks})

    # ------------------------------------------------------------------ the run
    def _find_run_dir(self) -> Path | None:
        """The run folder this trial made earlier: the one its last Tune checkpoint names, else the
        one whose ``sweep.json`` has its key (it died before its first report)."""
        checkpoint = tune.get_checkpoint()
        candidates = []
        if checkpoint is not None:
            with checkpoint.as_directory() as folder:
                state = json.loads((Path(folder) / STATE_FILE).read_text())
            candidates = [Path(state.get("run_dir", ""))]
        runs = Path(self.settings.log_folder, self.algo)
        candidates += [path.parent for path in sorted(runs.glob(f"{self.env}_*/{STATE_FILE}"))]
        for folder in candidates:
            found = read_state(folder)
            if found is not None and found.get("key") == self.key:
                self.state = found
                return folder
        return None

    def _fresh_argv(self) -> list[str]:
        s = self.settings
        argv = ["--algo", self.algo, "--env", self.env, "--seed", str(self.seed), "-f", s.log_folder]
        overrides = dict(s.hyperparams)
        if self.sampled:
            base, _ = resolve_hyperparams(s, self.algo, self.env)
            overrides = merge(overrides, to_hyperparams(self.sampled, base))
        argv += ["--hyperparams", *format_pairs(overrides)] if overrides else []
        argv += ["--env-kwargs", *format_pairs(s.env_kwargs)] if s.env_kwargs else []
        argv += ["-conf", s.conf_file] if s.conf_file else []
        for flag, value in (("-n", s.n_timesteps), ("--eval-freq", s.eval_freq),
                            ("--eval-episodes", s.eval_episodes), ("--save-freq", s.save_freq)):
            argv += [flag, str(value)] if value is not None else []
        return argv

    def _finish(self, clocks: dict[str, Any]) -> None:
        """The run reached its step count: drop the trial's checkpoint (the final model supersedes it), report."""
        assert self.run_dir is not None
        own = self.state.get("own_checkpoint")
        if own:
            _remove_checkpoint(self.run_dir / own)
        last = _last_evaluation(self.run_dir)
        self._save_state("finished", own_checkpoint=None, **clocks, **({"eval_return": last[1]} if last else {}))
        metrics: dict[str, Any] = {k: self.state[k] for k in ("timesteps", "env_steps_per_s", "wall_s", "eval_return")
                   if k in self.state}
        self._report({**metrics, "finished": True})

    def run(self) -> bool:
        """Train (or resume, or only report a finished run); ``False`` when stopped by the driver."""
        self.run_dir = self._find_run_dir()
        common = ["--vec-env", self.settings.vec_env, "--device", self.settings.device,
                  "--threads", str(self.settings.threads), "--no-progress", "--verbose", "0"]
        checkpoint = None
        if self.run_dir is not None:
            self.on_run_dir(self.run_dir)  # the clocks go on from the state found
            config = read_config(self.run_dir)
            target = int(config["hyperparams"]["n_timesteps"])
            if (self.run_dir / f"{self.env}.zip").is_file():  # trained to the end; its last report was lost
                self._finish({})
                return True
            checkpoint = latest_checkpoint(self.run_dir)
            match = CHECKPOINT_RE.match(checkpoint.name) if checkpoint else None
            if checkpoint is not None and match and int(match["steps"]) >= target:
                shutil.copy(checkpoint, self.run_dir / f"{self.env}.zip")  # stopped right at the end
                if vecnormalize_path(checkpoint).is_file():
                    shutil.copy(vecnormalize_path(checkpoint), self.run_dir / "vecnormalize.pkl")
                self._finish({"timesteps": int(match["steps"])})
                return True
            if checkpoint is None:  # failed before its first checkpoint: start again
                _discard(self.run_dir)
                self.run_dir = None
        argv = (["-i", str(checkpoint)] if checkpoint is not None else self._fresh_argv()) + common
        try:
            result = train.run(train.parse_args(argv), ["train.py", *argv], hooks=self)
        except BaseException as exc:  # SystemExit: Tune stopped the trial (ASHA) while it reported
            if isinstance(exc, SystemExit) and self.run_dir is not None:
                self._save_state("stopped")
            self._close_envs()
            raise
        clocks = self._clocks(result["model"].num_timesteps)
        if result["interrupted"]:
            self._save_state("interrupted", **clocks)
            return False
        self._finish(clocks)
        return True

    def _close_envs(self) -> None:
        """Close the envs of a run that did not return (a reused worker must not keep their processes)."""
        for venv in self._envs:
            try:
                if venv is not None:
                    venv.close()
            except Exception:
                pass


def _log_path() -> Path:
    """``train.log`` in the trial's Tune folder (``<storage>/<sweep>/<trial>/``; the working folder if remote)."""
    trial_dir = tune.get_context().get_trial_dir()
    folder = Path(trial_dir) if "://" not in trial_dir else Path.cwd()
    folder.mkdir(parents=True, exist_ok=True)
    return folder / "train.log"


def run_trial(config: dict[str, Any], settings: TrialSettings) -> None:
    """The Tune trainable: ``config`` holds ``algo``, ``env``, ``seed`` and, in a search, ``hp`` (the sampled point)."""
    th.set_num_threads(settings.threads)  # Ray sets OMP_NUM_THREADS; torch's pool is set here
    key = f"{settings.sweep}/{tune.get_context().get_trial_id()}"
    control = _Control(settings.control)
    control.call("started", key)
    try:
        finished = False
        if not control.call("stopping"):
            with open(_log_path(), "a") as log, redirect_stdout(log), redirect_stderr(log):
                finished = Trial(config, settings, key, control).run()
        if not finished:
            control.call("saved", key)
    finally:
        control.call("ended", key)
    if not finished:  # stopped by the driver with its checkpoint saved: wait until Tune stops this trial
        while True:
            time.sleep(60)
