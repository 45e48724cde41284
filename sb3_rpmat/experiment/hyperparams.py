"""Hyperparameter files: parsing, ``inherit``, merging, validation, schedules, and the model they make."""

from __future__ import annotations

import ast
import fnmatch
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.utils import LinearSchedule

from sb3_rpmat.experiment.errors import ExperimentError
from sb3_rpmat.presets import check_kwargs, get_spec

#: the package's hyperparameter files (package data: a wheel installs them as plain files beside the modules)
HYPERPARAMS_DIR = Path(__file__).resolve().parent.parent / "hyperparams"
#: keys of a hyperparameter section that configure the experiment, not the algorithm
EXPERIMENT_KEYS = ("n_timesteps", "n_envs", "normalize", "normalize_kwargs", "env_kwargs",
                   "eval_freq", "eval_episodes", "eval_sampled", "save_freq")
#: algorithm arguments that the scripts set from their own flags
RESERVED_KEYS = ("policy", "env", "seed", "device", "verbose", "tensorboard_log", "_init_setup_model")
SCHEDULE_KEYS = ("learning_rate", "clip_range", "clip_range_vf")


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
def load_section_file(path: Path, seen: tuple[Path, ...], missing: str) -> dict[str, Any]:
    """The mapping of sections in a YAML file of an ``inherit`` chain, with one-line errors.

    :param path: the file
    :param seen: the files that inherit from it (a repeat is a circular ``inherit``)
    :param missing: the message when the file does not exist
    :raises ExperimentError: circular, missing, invalid YAML or not a mapping
    """
    if path in seen:
        raise ExperimentError(f"{path}: circular 'inherit'")
    if not path.is_file():
        raise ExperimentError(missing)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ExperimentError(f"{path}: invalid YAML ({exc.__class__.__name__})") from None
    if not isinstance(data, dict):
        raise ExperimentError(f"{path}: expected a mapping of sections")
    return data


Section = dict[str, Any]


def _read_sections(path: Path, seen: tuple[Path, ...] = (),
                   inherited: Callable[[Section], Section] | None = None) -> dict[str, Section]:
    """Sections of a hyperparameter file, after its ``inherit: <file stem>`` parent's.

    :param inherited: applied to each section the file inherits (its own sections are kept as written)
    """
    data = load_section_file(path, seen, f"hyperparameter file {path} not found")
    parent = data.pop("inherit", None)
    sections = _read_sections(path.parent / f"{parent}.yml", (*seen, path), inherited) if parent else {}
    if inherited is not None:
        sections = {name: inherited(section) for name, section in sections.items()}
    for name, section in data.items():
        section = section or {}
        if not isinstance(section, dict):
            raise ExperimentError(f"{path}: section {name!r} must be a mapping")
        if isinstance(section.get("policy_kwargs"), str):
            section["policy_kwargs"] = _parse_dict_call(section["policy_kwargs"])
        sections[name] = merge(sections.get(name, {}), _coerce(section))
    return sections


def load_hyperparams(algo: str, env: str | None, conf_file: str | Path | None = None) -> dict[str, Any]:
    r"""The ``default`` section of ``sb3_rpmat/hyperparams/<algo>.yml`` merged with the ``<env>`` section.

    These are the settings ``train.py --algo <algo> --env <env>`` starts from, as written in the
    file: algorithm keyword arguments, ``policy_kwargs``, and the experiment keys of
    :data:`EXPERIMENT_KEYS` (``n_timesteps``, ``n_envs``, ``normalize``, ...). Schedules stay
    strings (``"lin_5e-5"``); :func:`model_kwargs` turns the rest into constructor arguments, and
    ``make_model(algo, env, env_name=env)`` applies them directly.

    A file that ``inherit``\ s another shares that file's settings with other presets: what the
    preset leaves unused there (``transformer.yml``'s ``score_scale`` for ``mat``, which has no
    priority scores; :meth:`~sb3_rpmat.presets.AlgoSpec.unused_keys`) is left out, while the
    file's own sections keep every key, for :func:`validate_hyperparams` to refuse.

    :param algo: a preset name
    :param env: an env name; envs without a section of their own get the default one and the
        pattern sections their name matches (:func:`env_section`); ``None``: the default section only
    :param conf_file: another YAML file with the same layout
    :return: the merged section (a new dict)
    """
    spec = get_spec(algo)
    path = Path(conf_file) if conf_file else HYPERPARAMS_DIR / f"{algo}.yml"
    return env_section(_read_sections(path, inherited=spec.drop_unused), env)


def is_pattern(name: str) -> bool:
    """Whether a section name is a glob pattern over env names (``smax_*``) rather than one env."""
    return any(char in name for char in "*?[")


def env_section(sections: Mapping[str, Mapping[str, Any]], env: str | None) -> dict[str, Any]:
    """What ``env`` gets from a file's sections: ``default``, then every pattern section matching it
    (``smax_*``, in file order, a parent file's first), then its own section, each merged over the
    last (``None``: ``default`` alone)."""
    merged = dict(sections.get("default", {}))
    if env is None:
        return merged
    for name, section in sections.items():
        if is_pattern(name) and fnmatch.fnmatchcase(env, name):
            merged = merge(merged, section)
    return merge(merged, sections.get(env, {}))


def validate_hyperparams(algo: str, hp: Mapping[str, Any]) -> None:
    """Raise :class:`ExperimentError` naming the first key that ``algo`` does not take or does not use.

    Past the experiment keys (:data:`EXPERIMENT_KEYS`) and the keys the scripts set
    (:data:`RESERVED_KEYS`), this is :func:`~sb3_rpmat.presets.check_kwargs`, the check that
    :func:`make_model` applies to its own arguments.
    """
    for key in hp:
        if key in RESERVED_KEYS:
            raise ExperimentError(f"hyperparameter {key!r} is set by a train.py flag (--{key.replace('_', '-')})")
    policy_kwargs = hp.get("policy_kwargs") or {}
    if not isinstance(policy_kwargs, Mapping):
        raise ExperimentError(f"policy_kwargs must be a mapping, got {policy_kwargs!r}")
    algo_kwargs = {key: value for key, value in hp.items() if key not in EXPERIMENT_KEYS and key != "policy_kwargs"}
    check_kwargs(algo, algo_kwargs, policy_kwargs)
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


def make_model(name: str, env: GymEnv, policy_kwargs: dict[str, Any] | None = None, env_name: str | None = None,
               **kwargs: Any) -> BaseAlgorithm:
    """Build the preset ``name`` on ``env`` with the settings of its hyperparameter file.

    The algorithm and policy keyword arguments of ``sb3_rpmat/hyperparams/<name>.yml``: its
    ``default`` section, merged with the ``<env_name>`` one when ``env_name`` is given, so that the
    model is the one ``train.py --algo name --env env_name`` trains (schedules such as
    ``"lin_5e-5"`` and names such as ``"nn.ReLU"`` resolved). The section's experiment keys
    (``n_timesteps``, ``n_envs``, ``normalize``, ``env_kwargs``, ``eval_freq``, ...; see
    :data:`EXPERIMENT_KEYS`) describe the env and the training run, which the caller builds, so
    they are not applied here: read them with :func:`load_hyperparams` (``n_steps`` and
    ``batch_size`` were chosen for ``n_envs`` envs).

    Precedence, lowest first: the preset's keyword arguments, the hyperparameter file's, then
    ``policy_kwargs`` and ``kwargs`` given here (policy kwargs merged key by key). Keywords the
    preset does not take or does not use, and those that would make it another preset, are
    refused (:func:`~sb3_rpmat.presets.check_kwargs`), as in a hyperparameter file.

    :param name: a key of :data:`~sb3_rpmat.presets.ALGOS`
    :param env: the (vectorised) joint env
    :param policy_kwargs: merged over the preset's and the file's policy kwargs
    :param env_name: an env name of the registry (``"ant8x1"``, ``"order_game"``, ...), whose
        section applies over the default one; ``None``: the default section alone
    :param kwargs: algorithm keyword arguments (``seed``, ``device``, ``verbose`` included), merged
        over the preset's and the file's
    :return: the algorithm, with its policy built
    :raises ExperimentError: an unknown preset (also a ``KeyError``), or a keyword it refuses (also
        a ``TypeError``)
    """
    spec = get_spec(name)
    check_kwargs(name, kwargs, policy_kwargs or {})
    hp = load_hyperparams(name, env_name)
    validate_hyperparams(name, hp)
    file_algo, file_policy = model_kwargs(hp)
    merged_policy = {**spec.policy_kwargs, **file_policy, **(policy_kwargs or {})}
    return spec.algo_class(spec.policy_class, env, policy_kwargs=merged_policy,
                           **{**spec.algo_kwargs, **file_algo, **kwargs})
