"""The experiment workflow behind ``train.py`` and ``evaluate.py``.

Everything a script should not have to know lives here: where hyperparameters come from and
which keys are valid, how a run folder is laid out, how the (normalised, monitored) vectorised
env is built, how an interrupted run is checkpointed and resumed, and how a run folder or a
checkpoint is loaded back for evaluation. A run folder looks like RL-Zoo's::

    logs/<algo>/<env>_<k>/
        config.yml          algo, env, env_kwargs, seed and the resolved hyperparameters
        command.txt         every command line that trained this run (one per resume)
        <env>.zip           the final model           vecnormalize.pkl
        best_model.zip      best evaluation so far    best_model_vecnormalize.pkl
        rl_model_<N>_steps.zip   periodic and interrupt checkpoints (+ rl_model_vecnormalize_<N>_steps.pkl)
        evaluations.npz     EvalCallback's timesteps / results / ep_lengths
        <i>.monitor.csv     one Monitor file per training env
        tb_<j>/             TensorBoard events (when tensorboard is installed)

Every user mistake raises :class:`ExperimentError` with a one-line message; the scripts print
it and exit with a non-zero status.
"""

from __future__ import annotations

import ast
import inspect
import multiprocessing
import os
import re
import signal
import sys
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import yaml
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecNormalize

import envs
from sb3_rpmat.presets import ALGOS, AlgoSpec, get_spec

HYPERPARAMS_DIR = Path(__file__).resolve().parent.parent / "hyperparams"
#: keys of a hyperparameter section that configure the experiment, not the algorithm
EXPERIMENT_KEYS = ("n_timesteps", "n_envs", "normalize", "normalize_kwargs", "env_kwargs",
                   "eval_freq", "eval_episodes", "save_freq")
#: algorithm arguments that the scripts set from their own flags
RESERVED_KEYS = ("policy", "env", "seed", "device", "verbose", "tensorboard_log", "_init_setup_model")
SCHEDULE_KEYS = ("learning_rate", "clip_range", "clip_range_vf")
#: info keys reported as an env metric by :func:`evaluate` (read at the end of each episode)
METRIC_KEYS = ("won", "score", "goal")
#: the first of these info keys becomes ``info["is_success"]``, which EvalCallback saves as ``successes``
SUCCESS_KEYS = ("won", "score")
VEC_ENVS: dict[str, type[DummyVecEnv] | type[SubprocVecEnv]] = {"dummy": DummyVecEnv, "subproc": SubprocVecEnv}
CHECKPOINT_RE = re.compile(r"^(?P<prefix>.+)_(?P<steps>\d+)_steps\.zip$")


class ExperimentError(Exception):
    """A user error (bad flag, file or hyperparameter), reported as one line."""


# ---------------------------------------------------------------------------------- parsing
def _coerce(value: Any) -> Any:
    """YAML 1.1 reads ``1e-4`` as a string: turn number-looking strings into numbers."""
    if isinstance(value, str):
        for cast in (int, float):
            try:
                return cast(value)
            except ValueError:
                pass
    if isinstance(value, dict):
        return {k: _coerce(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_coerce(v) for v in value]
    return value


def _parse_dict_call(text: str) -> dict[str, Any]:
    """``dict(a=1, net_arch=[64, 64], activation_fn=nn.ReLU)`` -> a dict (names kept as strings)."""
    try:
        node = ast.parse(text.strip(), mode="eval").body
    except SyntaxError as exc:
        raise ExperimentError(f"cannot parse {text!r}: {exc.msg}") from None
    if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict"
            and not node.args):
        raise ExperimentError(f"expected dict(key=value, ...), got {text!r}")
    out = {}
    for kw in node.keywords:
        if kw.arg is None:
            raise ExperimentError(f"cannot parse {text!r}: ** is not supported")
        try:
            out[kw.arg] = ast.literal_eval(kw.value)
        except ValueError:
            out[kw.arg] = ast.unparse(kw.value)  # a name such as nn.ReLU, resolved later
    return out


def parse_value(text: str) -> Any:
    """A command-line value: YAML (numbers, lists, ``{a: 1}``) or ``dict(...)``."""
    if text.strip().startswith("dict("):
        return _parse_dict_call(text)
    try:
        return _coerce(yaml.safe_load(text))
    except yaml.YAMLError as exc:
        raise ExperimentError(f"cannot parse value {text!r}: {exc.__class__.__name__}") from None


def parse_pairs(pairs: Sequence[str] | None, flag: str = "--hyperparams") -> dict[str, Any]:
    """``["key:value", ...]`` -> dict, values parsed with :func:`parse_value`."""
    out: dict[str, Any] = {}
    for pair in pairs or ():
        key, sep, text = pair.partition(":")
        if not sep or not key:
            raise ExperimentError(f"{flag} expects key:value, got {pair!r}")
        out[key.strip()] = parse_value(text)
    return out


def merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """Recursive dict merge (``override`` wins; nested dicts such as policy_kwargs are merged)."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


# ---------------------------------------------------------------------------- hyperparameters
def get_algo(name: str) -> AlgoSpec:
    """The preset ``name``, or an :class:`ExperimentError` listing the known ones."""
    try:
        return get_spec(name)
    except KeyError as exc:
        raise ExperimentError(str(exc.args[0])) from None


def _read_sections(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, dict[str, Any]]:
    """Sections of a hyperparameter file, after its ``inherit: <file stem>`` parent's."""
    if path in seen:
        raise ExperimentError(f"{path}: circular 'inherit'")
    if not path.is_file():
        raise ExperimentError(f"hyperparameter file {path} not found")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ExperimentError(f"{path}: invalid YAML ({exc.__class__.__name__})") from None
    if not isinstance(data, dict):
        raise ExperimentError(f"{path}: expected a mapping of sections")
    parent = data.pop("inherit", None)
    sections = _read_sections(path.parent / f"{parent}.yml", (*seen, path)) if parent else {}
    for name, section in data.items():
        section = section or {}
        if not isinstance(section, dict):
            raise ExperimentError(f"{path}: section {name!r} must be a mapping")
        if isinstance(section.get("policy_kwargs"), str):
            section["policy_kwargs"] = _parse_dict_call(section["policy_kwargs"])
        sections[name] = merge(sections.get(name, {}), _coerce(section))
    return sections


def load_hyperparams(algo: str, env: str, conf_file: str | Path | None = None) -> dict[str, Any]:
    """The ``default`` section of ``hyperparams/<algo>.yml`` merged with the ``<env>`` section.

    :param algo: a preset name
    :param env: an env name; envs without a section get the default one
    :param conf_file: another YAML file with the same layout
    """
    get_algo(algo)
    path = Path(conf_file) if conf_file else HYPERPARAMS_DIR / f"{algo}.yml"
    sections = _read_sections(path)
    return merge(sections.get("default", {}), sections.get(env, {}))


def _init_params(cls: type, follow_kwargs: bool) -> set[str]:
    """Named ``__init__`` parameters of ``cls``; with ``follow_kwargs`` also the parents' that ``**kwargs`` reaches."""
    names: set[str] = set()
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        params = inspect.signature(vars(klass)["__init__"]).parameters.values()
        named = {p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)} - {"self"}
        names |= named
        forwards = any(p.kind is p.VAR_KEYWORD for p in params)
        if not forwards or (named and not follow_kwargs):
            break
    return names


def validate_hyperparams(algo: str, hp: Mapping[str, Any]) -> None:
    """Raise :class:`ExperimentError` naming the first key that ``algo`` does not accept."""
    spec = get_algo(algo)
    algo_class, policy_class = spec.algo_class, spec.policy_class
    valid = (_init_params(algo_class, follow_kwargs=True) - set(RESERVED_KEYS)) | set(EXPERIMENT_KEYS)
    for key in hp:
        if key in RESERVED_KEYS:
            raise ExperimentError(f"hyperparameter {key!r} is set by a train.py flag (--{key.replace('_', '-')})")
        if key not in valid:
            raise ExperimentError(
                f"unknown hyperparameter {key!r} for {algo} ({algo_class.__name__}); valid: {', '.join(sorted(valid))}"
            )
    policy_kwargs = hp.get("policy_kwargs") or {}
    if not isinstance(policy_kwargs, Mapping):
        raise ExperimentError(f"policy_kwargs must be a mapping, got {policy_kwargs!r}")
    # policies: their own named parameters only (RPMATPolicy's **kwargs swallow SB3's loader arguments)
    valid_policy = _init_params(policy_class, follow_kwargs=False) - {"observation_space", "action_space",
                                                                       "lr_schedule"}
    for key, value in policy_kwargs.items():
        if key not in valid_policy:
            raise ExperimentError(
                f"unknown policy_kwargs key {key!r} for {algo} ({policy_class.__name__}); "
                f"valid: {', '.join(sorted(valid_policy))}"
            )
        if key in spec.policy_kwargs and spec.policy_kwargs[key] != value:
            raise ExperimentError(
                f"policy_kwargs {key!r} is what makes the preset {algo!r} ({key}={spec.policy_kwargs[key]!r}); "
                f"pick another --algo instead (known: {', '.join(ALGOS)})"
            )
    for key in ("n_envs", "n_timesteps"):
        if key in hp and (not isinstance(hp[key], (int, float)) or hp[key] < 1):
            raise ExperimentError(f"hyperparameter {key} must be a positive number, got {hp[key]!r}")


def _schedule(value: Any) -> Any:
    """``"lin_3e-4"`` -> a linear schedule from 3e-4 to 0; anything else unchanged."""
    if isinstance(value, str) and value.startswith("lin_"):
        try:
            return LinearSchedule(float(value[4:]), 0.0, 1.0)
        except ValueError:
            raise ExperimentError(f"cannot parse schedule {value!r} (expected lin_<float>)") from None
    return value


def _resolve_name(value: Any, key: str) -> Any:
    """``"nn.ReLU"`` / ``"th.optim.AdamW"`` -> the torch class."""
    if not isinstance(value, str):
        return value
    import torch

    obj: Any = {"nn": torch.nn, "th": torch, "torch": torch}
    parts = value.split(".")
    obj = obj.get(parts[0], getattr(torch.nn, parts[0], None))
    for part in parts[1:]:
        obj = getattr(obj, part, None)
    if not isinstance(obj, type):
        raise ExperimentError(f"policy_kwargs {key}: cannot resolve {value!r} (try nn.ReLU or th.optim.Adam)")
    return obj


def model_kwargs(hp: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Split resolved hyperparameters into ``(algo_kwargs, policy_kwargs)`` ready for the constructors."""
    algo_kwargs = {k: _schedule(v) if k in SCHEDULE_KEYS else v for k, v in hp.items()
                   if k not in EXPERIMENT_KEYS and k != "policy_kwargs"}
    policy_kwargs = dict(hp.get("policy_kwargs") or {})
    for key in ("activation_fn", "optimizer_class"):
        if key in policy_kwargs:
            policy_kwargs[key] = _resolve_name(policy_kwargs[key], key)
    return algo_kwargs, policy_kwargs


# ------------------------------------------------------------------------------- run folders
def new_run_dir(log_folder: str | Path, algo: str, env: str) -> Path:
    """Create ``<log_folder>/<algo>/<env>_<k>`` with the next free ``k`` (from 1)."""
    root = Path(log_folder) / algo
    root.mkdir(parents=True, exist_ok=True)
    pattern = re.compile(rf"^{re.escape(env)}_(\d+)$")
    k = max([int(m.group(1)) for p in root.iterdir() if (m := pattern.match(p.name))], default=0)
    while True:
        k += 1
        try:
            (root / f"{env}_{k}").mkdir()
            return root / f"{env}_{k}"
        except FileExistsError:  # another run took it meanwhile
            continue


def save_config(run_dir: Path, config: Mapping[str, Any]) -> Path:
    """Write ``config.yml`` (plain YAML: the hyperparameters as written, schedules as strings)."""
    path = run_dir / "config.yml"
    path.write_text(yaml.safe_dump(dict(config), sort_keys=False))
    return path


def append_command(run_dir: Path, argv: Sequence[str]) -> None:
    """Append the command line to ``command.txt`` (one line per start or resume)."""
    import shlex

    with open(run_dir / "command.txt", "a") as fh:
        fh.write(shlex.join(["python", *argv]) + "\n")


def remove_run_dir(run_dir: Path) -> None:
    """Remove a run folder that a failed start left with nothing but its config, command and monitor files."""
    run_dir = Path(run_dir)
    files = list(run_dir.iterdir()) if run_dir.is_dir() else []
    if all(p.name in ("config.yml", "command.txt") or p.name.endswith(".monitor.csv") for p in files):
        for p in files:
            p.unlink()
        run_dir.rmdir()


def read_config(run_dir: Path) -> dict[str, Any]:
    """``config.yml`` of a run folder (``ExperimentError`` if absent or unreadable)."""
    path = Path(run_dir) / "config.yml"
    if not path.is_file():
        raise ExperimentError(f"{run_dir} has no config.yml (is it a run folder made by train.py?)")
    try:
        config = yaml.safe_load(path.read_text())
    except yaml.YAMLError:
        raise ExperimentError(f"{path} is not valid YAML") from None
    if not isinstance(config, dict) or not {"algo", "env"} <= set(config):
        raise ExperimentError(f"{path} lacks 'algo' or 'env'")
    return config


def vecnormalize_path(checkpoint: Path) -> Path:
    """Where train.py keeps the VecNormalize statistics that belong to ``checkpoint``."""
    checkpoint = Path(checkpoint)
    match = CHECKPOINT_RE.match(checkpoint.name)
    if match:
        return checkpoint.with_name(f"{match['prefix']}_vecnormalize_{match['steps']}_steps.pkl")
    if checkpoint.stem == "best_model":
        return checkpoint.with_name("best_model_vecnormalize.pkl")
    return checkpoint.with_name("vecnormalize.pkl")


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The periodic or interrupt checkpoint with the most steps, if any."""
    found = [(int(m["steps"]), p) for p in Path(run_dir).glob("*_steps.zip") if (m := CHECKPOINT_RE.match(p.name))]
    return max(found)[1] if found else None


# ----------------------------------------------------------------------------------- envs
class JointVecNormalize(VecNormalize):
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


def _make_env(name: str, env_kwargs: Mapping[str, Any]) -> gymnasium.Env:
    """Env factory run inside each worker; SubprocVecEnv workers ignore Ctrl-C (the main process saves)."""
    if multiprocessing.parent_process() is not None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    return SuccessInfo(envs.make_env(name, **env_kwargs))


def check_env_name(name: str, env_kwargs: Mapping[str, Any], render_mode: str | None = None) -> None:
    """Build the env once so that a bad name, keyword or missing extra fails with one line."""
    kwargs = dict(env_kwargs, **({"render_mode": render_mode} if render_mode else {}))
    try:
        envs.make_env(name, **kwargs).close()
    except (envs.UnknownEnvError, envs.MissingExtraError, TypeError, ValueError) as exc:
        raise ExperimentError(str(exc)) from None


def make_env(
    name: str,
    env_kwargs: Mapping[str, Any] | None = None,
    n_envs: int = 1,
    seed: int | None = None,
    vec_env: str = "dummy",
    monitor_dir: Path | None = None,
    append_monitor: bool = False,
    normalize: bool = False,
    normalize_kwargs: Mapping[str, Any] | None = None,
    stats_path: Path | None = None,
    training: bool = True,
    render_mode: str | None = None,
) -> VecEnv:
    """The vectorised joint env: Monitor per env, then :class:`JointVecNormalize` if asked.

    :param name: a registered env name
    :param env_kwargs: keyword arguments for :func:`envs.make_env`
    :param n_envs: number of parallel envs
    :param seed: env ``i`` is seeded with ``seed + i``
    :param vec_env: ``"dummy"`` or ``"subproc"``
    :param monitor_dir: folder for ``<i>.monitor.csv`` (``None``: Monitor without a file)
    :param append_monitor: append to existing monitor files (resuming)
    :param normalize: wrap in :class:`JointVecNormalize`
    :param normalize_kwargs: extra ``VecNormalize`` keywords (``norm_reward``, ``clip_obs``, ...)
    :param stats_path: load the normalisation statistics from this file (implies ``normalize``)
    :param training: ``False`` freezes the statistics and reports raw rewards (evaluation)
    :param render_mode: passed to the env (``"rgb_array"`` for videos)
    """
    if vec_env not in VEC_ENVS:
        raise ExperimentError(f"--vec-env must be one of {', '.join(VEC_ENVS)}, got {vec_env!r}")
    kwargs = dict(env_kwargs or {}, **({"render_mode": render_mode} if render_mode else {}))
    check_env_name(name, kwargs)
    venv = make_vec_env(
        partial(_make_env, name, kwargs), n_envs=n_envs, seed=seed, vec_env_cls=VEC_ENVS[vec_env],
        monitor_dir=None if monitor_dir is None else str(monitor_dir),
        monitor_kwargs={"override_existing": not append_monitor},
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


def tensorboard_dir(requested: str | None, run_dir: Path) -> str | None:
    """The TensorBoard folder: ``requested``, else the run folder; ``None`` when tensorboard is missing."""
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401
    except ImportError:
        if requested:
            raise ExperimentError("--tensorboard-log needs the tensorboard package (pip install tensorboard)") from None
        return None
    return requested or str(run_dir)


# ------------------------------------------------------------------------------- callbacks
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
) -> tuple[CallbackList, InterruptCallback, EvalCallback | None]:
    """Checkpoints, evaluation and interrupt handling; frequencies are in env steps (divided by ``n_envs``).

    :param resume_at: ``num_timesteps`` of the model being resumed (keeps earlier evaluations)
    :param verbose: 1 prints each evaluation
    :return: the list to pass to ``learn``, the interrupt callback, the eval callback (or ``None``)
    """
    interrupt = InterruptCallback()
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
        )
        if resume_at is not None:
            _restore_evaluations(eval_callback, run_dir / "evaluations.npz", resume_at)
        callbacks.append(eval_callback)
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
    return _load_zip(get_algo(algo).algo_class, Path(checkpoint), device)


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
        get_algo(config["algo"])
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
def evaluate(model: BaseAlgorithm, venv: VecEnv, n_episodes: int = 32, deterministic: bool = True) -> dict[str, Any]:
    """Episode returns, lengths and the env's own metrics (info keys :data:`METRIC_KEYS`).

    :return: ``{"returns": array, "lengths": array, "metrics": {key: array}}``
    """
    metrics: dict[str, list[float]] = {}

    def record(locals_: dict[str, Any], _globals: dict[str, Any]) -> None:
        info = locals_["info"]
        if locals_["done"] and "episode" in info:
            for key in METRIC_KEYS:
                if key in info:
                    metrics.setdefault(key, []).append(float(info[key]))

    returns, lengths = evaluate_policy(model, venv, n_eval_episodes=n_episodes, deterministic=deterministic,
                                       return_episode_rewards=True, callback=record)
    return {"returns": np.asarray(returns, dtype=float), "lengths": np.asarray(lengths, dtype=int),
            "metrics": {k: np.asarray(v) for k, v in metrics.items()}}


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
    with imageio.get_writer(str(path), **options) as writer:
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
