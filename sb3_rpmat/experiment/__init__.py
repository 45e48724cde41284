"""The experiment workflow behind ``train.py`` and ``evaluate.py``.

Everything a script should not have to know lives here: where hyperparameters come from and
which keys are valid, how a run folder is laid out, how the (normalised, monitored) vectorised
env is built, how an interrupted run is checkpointed and resumed, and how a run folder or a
checkpoint is loaded back for evaluation. A run folder looks like RL-Zoo's::

    logs/<algo>/<env>_<k>/
        config.yml          algo, env, env_kwargs, seed, vec_env and the resolved hyperparameters
        command.txt         every command line that trained this run (one per resume)
        <env>.zip           the final model           vecnormalize.pkl
        best_model.zip      best evaluation so far    best_model_vecnormalize.pkl
        rl_model_<N>_steps.zip   periodic, latest (at each evaluation) and interrupt checkpoints
                                 (+ rl_model_vecnormalize_<N>_steps.pkl)
        evaluations.npz     EvalCallback's timesteps / results / ep_lengths (/ successes)
        <i>.monitor.csv     one Monitor file per training env
        tb_<j>/             TensorBoard events (when tensorboard is installed)

Every user mistake raises :class:`ExperimentError` with a one-line message; the scripts print
it and exit with a non-zero status.

The package, one module per concern:

- :mod:`~sb3_rpmat.experiment.hyperparams`: hyperparameter files, command-line values, validation
- :mod:`~sb3_rpmat.experiment.runs`: run folders, ``config.yml``, checkpoint and statistics paths
- :mod:`~sb3_rpmat.experiment.vec_env`: the vectorised env (:class:`JointVecNormalize`, :class:`SuccessInfo`)
- :mod:`~sb3_rpmat.experiment.callbacks`: checkpoints, evaluation, interrupt handling, saving, :class:`RunHooks`
- :mod:`~sb3_rpmat.experiment.loading`: loading a run back, :func:`evaluate`, :func:`record_video`
- :mod:`~sb3_rpmat.experiment.progress`: progress bars and lines (:class:`Progress`, :class:`TrainingProgress`)

Every public name is importable from ``sb3_rpmat.experiment`` itself. Sweeps and searches on Ray
Tune (``sweep.py``, the ``[sweep]`` extra) live in :mod:`~sb3_rpmat.experiment.sweep`, imported on
its own so that the rest works without Ray.
"""

from sb3_rpmat.experiment.callbacks import (
    InterruptCallback,
    PeriodicCheckpoint,
    RunEvalCallback,
    RunHooks,
    SaveLatest,
    make_callbacks,
    save_checkpoint,
    save_model,
)
from sb3_rpmat.experiment.errors import ExperimentError
from sb3_rpmat.experiment.hyperparams import (
    EXPERIMENT_KEYS,
    HYPERPARAMS_DIR,
    RESERVED_KEYS,
    SCHEDULE_KEYS,
    is_pattern,
    load_hyperparams,
    make_model,
    merge,
    model_kwargs,
    parse_pairs,
    parse_value,
    validate_hyperparams,
)
from sb3_rpmat.experiment.hyperparams import _read_sections as _read_sections  # used by tests/test_train.py
from sb3_rpmat.experiment.loading import (
    METRIC_KEYS,
    LoadedRun,
    check_spaces,
    evaluate,
    load_for_training,
    load_run,
    record_video,
)
from sb3_rpmat.experiment.progress import Progress, TrainingProgress
from sb3_rpmat.experiment.runs import (
    CHECKPOINT_RE,
    append_command,
    atomic_write,
    checkpoint_problem,
    is_finished,
    latest_checkpoint,
    new_run_dir,
    read_config,
    remove_checkpoint,
    remove_run_dir,
    resume_checkpoint,
    save_config,
    saved_steps,
    tensorboard_dir,
    vecnormalize_path,
)
from sb3_rpmat.experiment.vec_env import (
    SUCCESS_KEYS,
    SUCCESS_LABELS,
    VEC_ENV_CHOICES,
    VEC_ENVS,
    JointVecNormalize,
    SuccessInfo,
    check_env_name,
    make_env,
    resolve_vec_env,
    success_label,
)

__all__ = [
    "CHECKPOINT_RE",
    "EXPERIMENT_KEYS",
    "HYPERPARAMS_DIR",
    "METRIC_KEYS",
    "RESERVED_KEYS",
    "SCHEDULE_KEYS",
    "SUCCESS_KEYS",
    "SUCCESS_LABELS",
    "VEC_ENV_CHOICES",
    "VEC_ENVS",
    "ExperimentError",
    "InterruptCallback",
    "JointVecNormalize",
    "LoadedRun",
    "RunHooks",
    "PeriodicCheckpoint",
    "Progress",
    "RunEvalCallback",
    "SaveLatest",
    "SuccessInfo",
    "TrainingProgress",
    "append_command",
    "atomic_write",
    "checkpoint_problem",
    "check_env_name",
    "check_spaces",
    "evaluate",
    "is_finished",
    "is_pattern",
    "latest_checkpoint",
    "load_for_training",
    "load_hyperparams",
    "load_run",
    "make_callbacks",
    "make_env",
    "make_model",
    "merge",
    "model_kwargs",
    "new_run_dir",
    "parse_pairs",
    "parse_value",
    "read_config",
    "record_video",
    "remove_checkpoint",
    "remove_run_dir",
    "resolve_vec_env",
    "resume_checkpoint",
    "save_checkpoint",
    "save_config",
    "save_model",
    "saved_steps",
    "success_label",
    "tensorboard_dir",
    "validate_hyperparams",
    "vecnormalize_path",
]
