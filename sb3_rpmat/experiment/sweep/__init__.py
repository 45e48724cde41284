"""Many runs on Ray Tune: grids over algorithms x envs x seeds, and Optuna searches with ASHA.

Ray Tune schedules the trials (one CPU each unless told otherwise: ``tune.with_resources``), on
this machine or on a cluster (``address="auto"`` joins one started with ``ray start``); every
trial is a ``train.py`` run (:mod:`~sb3_rpmat.experiment.sweep.trial`). A sweep is a Tune
experiment ``<storage>/<name>/`` (by default ``<log-folder>/sweeps/<name>/``, which also
receives ``summary.md`` / ``summary.csv`` and, for a search, ``best.yml``):

- grid: ``Tuner`` over ``grid_search`` of algo, env and seed; the name hashes the command, so
  running the same command again restores the experiment (``Tuner.restore``): finished trials
  are skipped, unfinished ones resume from their checkpoints;
- search: ``OptunaSearch`` over the space of :mod:`~sb3_rpmat.experiment.sweep.space`, ``ASHAScheduler``
  on the evaluation returns (``timesteps`` as its clock), ``resume=True`` continues the study;
- faults: a trial whose worker dies is restarted (``FailureConfig(max_failures)``) and resumes
  from its newest checkpoint; Ctrl-C (or SIGTERM) asks every running trial to save a checkpoint,
  waits for them, then stops Tune, which saves the experiment for the next run.

Needs the ``[sweep]`` extra (``ray[tune]``, ``optuna``).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import threading
import time
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from sb3_rpmat.experiment.errors import ExperimentError

try:
    import ray
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler
    from ray.tune.search.optuna import OptunaSearch
except ImportError:  # pragma: no cover - depends on the installation
    raise ExperimentError("sweeps need the sweep extra: pip install -e '.[sweep]' (ray[tune], optuna)") from None

from sb3_rpmat.experiment.hyperparams import parse_pairs, validate_hyperparams
from sb3_rpmat.experiment.sweep import space as sweep_space
from sb3_rpmat.experiment.sweep import summary as sweep_summary
from sb3_rpmat.experiment.sweep.trial import SweepControl, TrialSettings, resolve_hyperparams, run_trial
from sb3_rpmat.experiment.vec_env import VEC_ENV_CHOICES, check_env_name
from sb3_rpmat.presets import get_spec


@dataclass
class SweepOptions:
    """What ``sweep.py`` parses; the train.py flags mean what they mean for train.py."""

    algos: list[str] = field(default_factory=lambda: ["rpmat"])
    envs: list[str] = field(default_factory=lambda: ["ant8x1"])
    seeds: list[int] = field(default_factory=lambda: [0])
    tune: bool = False  # search instead of grid (one algo, env and seed)
    trials: int = 20  # search: number of trials
    space: str | None = None  # search: space file (default sb3_rpmat/hyperparams/search/<algo>.yml)
    resume: bool = False  # search: continue the study of this name
    n_timesteps: int | None = None
    log_folder: str = "logs"
    hyperparams: Sequence[str] = ()
    env_kwargs: Sequence[str] = ()
    conf_file: str | None = None
    eval_freq: int | None = None
    eval_episodes: int | None = None
    save_freq: int | None = None
    vec_env: str = "auto"
    name: str | None = None
    cpus_per_trial: int = 1
    gpus_per_trial: float = 0.0
    concurrent: int | None = None
    address: str | None = None
    storage: str | None = None
    max_failures: int = 3
    grace_period: int | None = None  # ASHA: env steps before a trial may be stopped
    reduction_factor: float = 3.0
    stop_timeout: float = 600.0  # Ctrl-C: seconds to wait for the trials' checkpoints


@dataclass
class SweepResult:
    """What a sweep did: its folder, the summary, the trials started this time, the best configuration."""

    name: str
    folder: Path
    rows: list[sweep_summary.Row]
    summary: Path
    started: list[str]
    interrupted: bool
    best: sweep_summary.Best | None = None


#: Tune's classic output (its status table every 30 s, no per-trial boxes); no warning that the
#: small per-evaluation checkpoints of short trials make it snapshot its state often
QUIET_TUNE = {"RAY_AIR_NEW_OUTPUT": "0", "TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S": "0"}


def trial_name(trial: Any) -> str:
    """``rpmat_order_game_s0_00003`` (algo, env, seed, the trial's number)."""
    return sweep_summary.trial_name(trial.config, trial.trial_id)


@contextmanager
def _environ(**values: str) -> Iterator[None]:
    """Set environment variables for the duration (the ones already set win)."""
    added = {k: v for k, v in values.items() if k not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for key in added:
            os.environ.pop(key, None)


class SweepProgress(tune.Callback):
    """One line per trial status change (Tune's own table comes on top)."""

    @staticmethod
    def _line(trial: Any, text: str) -> None:
        print(f"[sweep] {trial_name(trial)}: {text}", flush=True)

    def on_trial_start(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._line(trial, "running" + (f" (restart {trial.num_failures})" if trial.num_failures else ""))

    def on_trial_recover(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._line(trial, f"failed (failure {trial.num_failures}); restarting from its last checkpoint")

    def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._line(trial, f"failed after {trial.num_failures} failures; see {trial.error_file}")

    def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        r = trial.last_result or {}
        what = "finished" if r.get("finished") else "stopped early (ASHA)"
        ret = r.get("eval_return")
        ret = "–" if ret is None else f"{ret:.3f}"
        self._line(trial, f"{what} at {r.get('timesteps')} steps, return {ret}, {r.get('env_steps_per_s', 0):.0f} "
                          f"env-steps/s, {r.get('wall_s', 0):.1f} s, {r.get('run_dir')}")


class _GracefulStop:
    """Ctrl-C / SIGTERM: every running trial saves a checkpoint, then Tune is stopped (SIGUSR1,
    which Tune always handles: it saves the experiment state). A second Ctrl-C stops Tune at once."""

    def __init__(self, control: Any, timeout: float) -> None:
        self.control, self.timeout = control, timeout
        self.requested = threading.Event()
        self._done = threading.Event()
        self._count = 0
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _GracefulStop:
        if threading.current_thread() is threading.main_thread():
            os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = "1"  # ours replaces it
            self._previous = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}
            threading.Thread(target=self._watch, daemon=True).start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._done.set()
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        os.environ.pop("TUNE_DISABLE_SIGINT_HANDLER", None)

    def _handle(self, signum: int, frame: Any) -> None:
        self._count += 1
        if self._count == 1:
            print(f"\n[sweep] {signal.Signals(signum).name}: every running trial saves a checkpoint, then the sweep "
                  "stops (Ctrl-C again: stop now, losing what the trials did since their last evaluation)", flush=True)
            self.requested.set()
        elif self._count == 2:
            self._stop_tune()
        else:
            raise KeyboardInterrupt

    @staticmethod
    def _stop_tune(wait: bool = False) -> None:
        """SIGUSR1 to this process, once Tune handles it (it installs its handler in ``fit``)."""
        while signal.getsignal(signal.SIGUSR1) in (signal.SIG_DFL, None):
            if not wait:
                raise KeyboardInterrupt
            time.sleep(0.1)
        os.kill(os.getpid(), signal.SIGUSR1)

    def _watch(self) -> None:
        while not self.requested.wait(0.5):
            if self._done.is_set():
                return
        ray.get(self.control.stop.remote())
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline and not self._done.is_set():
            if not ray.get(self.control.status.remote())["running"]:
                break
            time.sleep(0.5)
        saved = ray.get(self.control.status.remote())["saved"]
        print(f"[sweep] {len(saved)} trial(s) saved their checkpoints; stopping Tune", flush=True)
        if not self._done.is_set():
            self._stop_tune(wait=True)


def _sweep_name(options: SweepOptions, log_folder: Path) -> str:
    if options.name:
        return options.name
    if options.tune:
        return f"tune-{options.algos[0]}-{options.envs[0]}"
    spec = {k: v for k, v in asdict(options).items() if k in (
        "n_timesteps", "hyperparams", "env_kwargs", "conf_file", "eval_freq", "eval_episodes", "save_freq", "vec_env")}
    spec |= {"algos": sorted(set(options.algos)), "envs": sorted(set(options.envs)),
             "seeds": sorted(set(options.seeds)), "log_folder": str(log_folder)}
    return "grid-" + hashlib.sha1(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()[:8]


#: what a sweep is started with and keeps: Tune restores its own schedule, searcher and concurrency,
#: and the trials their own settings, so a resume that asks for other values would not get them
STARTED_WITH = ("algos", "envs", "seeds", "tune", "trials", "space", "n_timesteps", "hyperparams", "env_kwargs",
                "conf_file", "eval_freq", "eval_episodes", "save_freq", "vec_env", "cpus_per_trial",
                "gpus_per_trial", "concurrent", "grace_period", "reduction_factor")
OPTIONS_FILE = "options.json"


def _started_with(options: SweepOptions) -> dict[str, Any]:
    return json.loads(json.dumps({k: v for k, v in asdict(options).items() if k in STARTED_WITH}, default=str))


def _check_resume(options: SweepOptions, folder: Path, name: str) -> None:
    """Refuse to continue a sweep with other settings than it started with (``options.json``)."""
    path = folder / OPTIONS_FILE
    if not path.is_file():  # a sweep from before the file existed
        return
    saved, given = json.loads(path.read_text()), _started_with(options)
    differ = [k for k in STARTED_WITH if k in saved and saved[k] != given[k]]
    if differ:
        flags = ", ".join(f"--{k.replace('_', '-')} {given[k]!r} (it started with {saved[k]!r})" for k in differ)
        raise ExperimentError(f"sweep {name} continues with the settings it started with: drop or restore {flags}; "
                              "--name starts another")


def _check(options: SweepOptions) -> None:
    """Fail before Ray starts, with one line, on anything train.py would refuse."""
    if not options.algos or not options.envs or not options.seeds:
        raise ExperimentError("give at least one --algos, --envs and --seeds")
    if options.tune and (len(options.algos), len(options.envs), len(options.seeds)) != (1, 1, 1):
        raise ExperimentError("--tune searches one --algo, one --env and one seed")
    if options.vec_env not in VEC_ENV_CHOICES:
        raise ExperimentError(f"--vec-env must be one of {', '.join(VEC_ENV_CHOICES)}")
    if options.cpus_per_trial < 1 or options.gpus_per_trial < 0 or options.trials < 1:
        raise ExperimentError("--cpus-per-trial and --trials must be >= 1, --gpus-per-trial >= 0")
    for algo in options.algos:
        get_spec(algo)


def _settings(options: SweepOptions, name: str, log_folder: Path) -> TrialSettings:
    return TrialSettings(
        sweep=name, log_folder=str(log_folder), n_timesteps=options.n_timesteps,
        hyperparams=parse_pairs(options.hyperparams), env_kwargs=parse_pairs(options.env_kwargs, "--env-kwargs"),
        conf_file=str(Path(options.conf_file).resolve()) if options.conf_file else None,
        eval_freq=options.eval_freq, eval_episodes=options.eval_episodes, save_freq=options.save_freq,
        vec_env=options.vec_env, threads=options.cpus_per_trial,
        device="cuda" if options.gpus_per_trial > 0 else "cpu", control=f"sb3_rpmat_sweep:{name}:{uuid.uuid4().hex}",
    )


def _search(options: SweepOptions, settings: TrialSettings
            ) -> tuple[dict[str, Any], tune.TuneConfig, list[str], list[tuple[str, dict[str, Any]]]]:
    """Optuna over the space, ASHA on the returns: the search part of the param space, TuneConfig,
    its keys, and the points it trains first."""
    algo, env = options.algos[0], options.envs[0]
    base, _ = resolve_hyperparams(settings, algo, env)
    where = options.space or str(sweep_space.SEARCH_DIR / f"{algo}.yml")
    space = sweep_space.fix_keys(sweep_space.load_space(algo, env, options.space), settings.hyperparams)
    sweep_space.check_space(algo, space, base, where)
    n, eval_freq = int(base["n_timesteps"]), int(base.get("eval_freq", 0))
    if not 0 < eval_freq <= n:
        raise ExperimentError(f"a search needs evaluations: eval_freq is {eval_freq} for {n} steps (--eval-freq)")
    grace = options.grace_period or max(eval_freq, int(n / options.reduction_factor**2))
    scheduler = ASHAScheduler(time_attr="timesteps", max_t=n, grace_period=min(grace, n),
                              reduction_factor=options.reduction_factor, stop_last_trials=False)
    points, notes = sweep_space.start_points(algo, env, space, base, options.space)
    for note in notes:
        print(f"[sweep] {note}", flush=True)
    for label, point in points:
        print(f"[sweep] first trials: {label} " + " ".join(f"{k}={v}" for k, v in point.items()), flush=True)
    search = OptunaSearch(seed=options.seeds[0], points_to_evaluate=[search_point(p) for _, p in points] or None)
    config = tune.TuneConfig(metric="eval_return", mode="max", search_alg=search, scheduler=scheduler,
                             num_samples=options.trials)
    keys = [key for key, _ in sweep_space.leaves(space)]
    return {"hp": sweep_space.to_domains(space)}, config, keys, points


def search_point(point: dict[str, Any]) -> dict[str, Any]:
    """A point of the space (dotted keys) as Optuna's names for the ``hp`` part of the param space."""
    return {"hp/" + key.replace(".", "/"): value for key, value in point.items()}


def run_sweep(options: SweepOptions, callbacks: Sequence[tune.Callback] = ()) -> SweepResult:
    """Run (or continue) a grid or a search; print and write the summary.

    :param callbacks: more Tune callbacks, run in this process (a restored sweep keeps its first run's)
    :return: the sweep's name, folder and summary, the trials started this time, whether it was
        interrupted, and a search's best configuration
    """
    _check(options)
    log_folder = Path(options.log_folder).resolve()  # a trial's working folder is Tune's, not ours
    name = _sweep_name(options, log_folder)
    settings = _settings(options, name, log_folder)
    for algo in options.algos:
        for env in options.envs:
            hp, env_kwargs = resolve_hyperparams(settings, algo, env)
            validate_hyperparams(algo, hp)
            check_env_name(env, env_kwargs)
    folder = log_folder / "sweeps" / name
    storage = options.storage or str(log_folder / "sweeps")
    storage = storage if "://" in storage else str(Path(storage).resolve())
    experiment = f"{storage.rstrip('/')}/{name}"
    exists = tune.Tuner.can_restore(experiment)
    if options.tune and exists and not options.resume:
        raise ExperimentError(f"the search {name} exists ({experiment}): --resume continues it, --name starts another")
    if options.resume and not exists:
        raise ExperimentError(f"nothing to resume: no sweep {name} in {storage}")
    if exists:
        _check_resume(options, folder, name)
    else:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / OPTIONS_FILE).write_text(json.dumps(_started_with(options), indent=1) + "\n")

    space: dict[str, Any] = {"algo": tune.grid_search(list(dict.fromkeys(options.algos))),
                             "env": tune.grid_search(list(dict.fromkeys(options.envs))),
                             "seed": tune.grid_search(list(dict.fromkeys(options.seeds)))}
    config, columns = tune.TuneConfig(), {key: key for key in ("algo", "env", "seed")}
    if options.tune and not exists:
        space = {"algo": options.algos[0], "env": options.envs[0], "seed": options.seeds[0]}
        extra, config, keys, points = _search(options, settings)
        sweep_summary.write_starts(points, folder)
        space |= extra
        columns = {"hp/" + key.replace(".", "/"): key.rsplit(".", 1)[-1] for key in keys}

    started_ray = not ray.is_initialized()
    if started_ray:  # the trials' own output goes to train.log in their trial folders
        ray.init(address=options.address or "local", include_dashboard=False, log_to_driver=False)
    control = SweepControl.options(name=settings.control).remote()  # type: ignore[attr-defined]
    try:
        resources = {"cpu": options.cpus_per_trial, "gpu": options.gpus_per_trial}
        trainable = tune.with_resources(tune.with_parameters(run_trial, settings=settings), resources)
        print(f"[sweep] {name}: {'continuing' if exists else 'starting'}; folder {folder}", flush=True)
        if exists:
            tuner = tune.Tuner.restore(experiment, trainable, resume_unfinished=True, resume_errored=True)
        else:
            config.max_concurrent_trials = options.concurrent
            config.reuse_actors = True
            config.trial_name_creator = config.trial_dirname_creator = trial_name
            reporter = tune.CLIReporter(
                metric_columns={"timesteps": "steps", "eval_return": "return", "env_steps_per_s": "env-steps/s"},
                parameter_columns=columns, max_report_frequency=30)
            run_config = tune.RunConfig(
                name=name, storage_path=storage, verbose=1, progress_reporter=reporter,
                callbacks=[SweepProgress(), *callbacks],
                failure_config=tune.FailureConfig(max_failures=options.max_failures),
                checkpoint_config=tune.CheckpointConfig(num_to_keep=2),
            )
            tuner = tune.Tuner(trainable, param_space=space, tune_config=config, run_config=run_config)
        with _GracefulStop(control, options.stop_timeout) as stop, _environ(**QUIET_TUNE):
            results = tuner.fit()
        status = ray.get(control.status.remote())
    finally:
        ray.kill(control)
        if started_ray:
            ray.shutdown()

    table = sweep_summary.rows(sweep_summary.results_of(results), interrupted=stop.requested.is_set(),
                               starts=sweep_summary.read_starts(folder) if options.tune else None)
    summary = sweep_summary.write(table, folder)
    curves = sweep_summary.plot_trials(table, folder)
    print("\n" + sweep_summary.markdown(table) + f"\nsummary      {summary}"
          + (f"\ncurves       {curves}" if curves else ""), flush=True)
    best = sweep_summary.write_best(sweep_summary.results_of(results), folder, name) if options.tune else None
    if best is not None:
        print(f"best         {best.path} (trial {best.trial}, return {best.final_return:.4g})\n"
              f"train it     python train.py --algo {best.config['algo']} --env {best.config['env']} -conf {best.path}")
    if stop.requested.is_set():
        print("interrupted: every trial kept its checkpoint; run the same command again to continue"
              + (" (with --resume)" if options.tune else ""))
    return SweepResult(name, folder, table, summary, status["started"], stop.requested.is_set(), best)
