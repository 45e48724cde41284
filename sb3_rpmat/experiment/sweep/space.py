"""Search spaces of ``sweep.py --tune``: ``sb3_rpmat/hyperparams/search/<algo>.yml`` -> Ray Tune domains
-> hyperparameters.

A search-space file has the layout of a hyperparameter file (``inherit: <stem>``, a ``default``
section, one section per env merged over it) but each value is a distribution, one key each::

    learning_rate: {loguniform: [1.0e-5, 1.0e-3]}
    clip_range: {uniform: [0.05, 0.3]}
    n_epochs: {int: [2, 15]}                  # both ends included; logint: log-spaced
    rollout: {choice: ["8x500", "16x250"]}    # n_envs x n_steps
    minibatches: {choice: [10, 20, 40]}       # batch_size = n_envs * n_steps / minibatches
    policy_kwargs:
      score_scale: {uniform: [1.0, 10.0]}

``rollout`` and ``minibatches`` are the two keys that are not hyperparameters themselves
(:data:`DERIVED_KEYS`); every other key is a constructor argument or a ``policy_kwargs`` key of
the preset, checked like ``train.py --hyperparams``. An env section replaces a distribution
whole (it is not merged key by key).

A section may also list ``start:`` points, plain values of some of the space's keys, which the
search trains first, after the preset's own settings (:func:`start_points`)::

    start:
      - {learning_rate: 5.0e-4, clip_range: 0.1, n_epochs: 5, rollout: "20x200", minibatches: 1}
"""

from __future__ import annotations

import inspect
import itertools
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from sb3_rpmat.experiment.errors import ExperimentError
from sb3_rpmat.experiment.hyperparams import (
    HYPERPARAMS_DIR,
    _coerce,
    load_section_file,
    merge,
    validate_hyperparams,
)
from sb3_rpmat.presets import get_spec

SEARCH_DIR = HYPERPARAMS_DIR / "search"
#: distribution names of a search-space file
DISTRIBUTIONS = ("loguniform", "uniform", "int", "logint", "choice")
#: keys of a space that set other hyperparameters: rollout -> n_envs, n_steps; minibatches -> batch_size
DERIVED_KEYS = ("rollout", "minibatches")
#: key of a space-file section that lists the points a search trains first (not a distribution)
START_KEY = "start"


def _is_spec(value: Any) -> bool:
    return isinstance(value, Mapping) and len(value) == 1 and next(iter(value)) in DISTRIBUTIONS


def _merge_space(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """Like :func:`merge`, but a distribution replaces the one it overrides whole."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and not _is_spec(value) and isinstance(out.get(key), Mapping) \
                and not _is_spec(out[key]):
            out[key] = _merge_space(out[key], value)
        else:
            out[key] = value
    return out


def _read_space(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, dict[str, Any]]:
    known = ", ".join(sorted(p.stem for p in SEARCH_DIR.glob("*.yml")))
    data = load_section_file(path, seen, f"search space {path} not found (in {SEARCH_DIR}: {known})")
    parent = data.pop("inherit", None)
    sections = _read_space(path.parent / f"{parent}.yml", (*seen, path)) if parent else {}
    for name, section in data.items():
        if not isinstance(section or {}, dict):
            raise ExperimentError(f"{path}: section {name!r} must be a mapping")
        sections[name] = _merge_space(sections.get(name, {}), _coerce(section or {}))
    return sections


def _check_spec(key: str, spec: Mapping[str, Any], where: Path) -> None:
    (kind, args), = spec.items()
    if kind == "choice":
        ok = isinstance(args, list) and args and all(isinstance(v, (bool, int, float, str)) for v in args)
        if not ok:
            raise ExperimentError(f"{where}: {key}: choice needs a list of numbers or strings, got {args!r}")
        return
    if not (isinstance(args, list) and len(args) == 2 and all(isinstance(v, (int, float)) for v in args)
            and args[0] < args[1]):
        raise ExperimentError(f"{where}: {key}: {kind} needs [low, high] with low < high, got {args!r}")
    if kind in ("loguniform", "logint") and args[0] <= 0:
        raise ExperimentError(f"{where}: {key}: {kind} needs low > 0, got {args!r}")
    if kind in ("int", "logint") and not all(isinstance(v, int) for v in args):
        raise ExperimentError(f"{where}: {key}: {kind} needs integer bounds, got {args!r}")


def leaves(space: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Mapping[str, Any]]]:
    """``(dotted key, distribution)`` of every distribution in ``space``: ``("policy_kwargs.score_scale", {...})``."""
    out = []
    for key, value in space.items():
        if _is_spec(value):
            out.append((prefix + key, value))
        elif isinstance(value, Mapping):
            out += leaves(value, f"{prefix}{key}.")
        else:
            raise ExperimentError(f"{prefix + key}: expected a distribution such as {{loguniform: [1e-5, 1e-3]}} "
                                  f"(one of {', '.join(DISTRIBUTIONS)}), got {value!r}")
    return out


def flatten(values: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested values -> dotted keys (``{"policy_kwargs": {"n_roles": 4}}`` -> ``{"policy_kwargs.n_roles": 4}``)."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, Mapping):
            out |= flatten(value, f"{prefix}{key}.")
        else:
            out[prefix + key] = value
    return out


def parse_rollout(text: Any) -> tuple[int, int]:
    """``"8x500"`` -> ``(n_envs, n_steps)``."""
    try:
        n_envs, n_steps = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise ExperimentError(f"rollout must read <n_envs>x<n_steps>, e.g. 8x500, got {text!r}") from None
    return n_envs, n_steps


def _section(algo: str, env: str, path: str | Path | None) -> dict[str, Any]:
    get_spec(algo)
    sections = _read_space(Path(path) if path else SEARCH_DIR / f"{algo}.yml")
    return _merge_space(sections.get("default", {}), sections.get(env, {}))


def load_space(algo: str, env: str, path: str | Path | None = None) -> dict[str, Any]:
    """The ``default`` section of the space file merged with the ``<env>`` section (distributions, nested).

    :param path: another file with the same layout (default: ``sb3_rpmat/hyperparams/search/<algo>.yml``)
    """
    path = Path(path) if path else SEARCH_DIR / f"{algo}.yml"
    space = _section(algo, env, path)
    space.pop(START_KEY, None)
    found = leaves(space)
    if not found:
        raise ExperimentError(f"{path}: the search space for {algo} on {env} is empty")
    for key, spec in found:
        _check_spec(key, spec, path)
    for key in ("rollout", "minibatches"):
        if key in space and "choice" not in space[key]:
            raise ExperimentError(f"{path}: {key} must be a choice (so that every rollout splits evenly)")
    for value in space.get("rollout", {}).get("choice", []):
        parse_rollout(value)
    return space


def fix_keys(space: Mapping[str, Any], fixed: Mapping[str, Any]) -> dict[str, Any]:
    """Take the keys that ``--hyperparams`` fixes out of the space (a fixed n_envs / n_steps fixes
    ``rollout``, a fixed batch_size ``minibatches``)."""
    drop = set(fixed) | ({"rollout"} if {"n_envs", "n_steps"} & set(fixed) else set()) \
        | ({"minibatches"} if "batch_size" in fixed else set())
    out = {}
    for key, value in space.items():
        if key == "policy_kwargs" and isinstance(fixed.get(key), Mapping):
            value = {k: v for k, v in value.items() if k not in fixed[key]}
            if value:
                out[key] = value
        elif key not in drop:
            out[key] = value
    return out


def to_domains(space: Mapping[str, Any]) -> dict[str, Any]:
    """Nested dict of Ray Tune domains (``tune.loguniform`` ...), as ``param_space`` takes them."""
    from ray import tune

    out: dict[str, Any] = {}
    for key, value in space.items():
        if not _is_spec(value):
            out[key] = to_domains(value)
            continue
        (kind, args), = value.items()
        out[key] = {"loguniform": lambda a: tune.loguniform(*a), "uniform": lambda a: tune.uniform(*a),
                    "int": lambda a: tune.randint(a[0], a[1] + 1), "logint": lambda a: tune.lograndint(a[0], a[1] + 1),
                    "choice": tune.choice}[kind](args)
    return out


def to_hyperparams(sampled: Mapping[str, Any], base: Mapping[str, Any]) -> dict[str, Any]:
    """Sampled values -> hyperparameter overrides (``rollout`` and ``minibatches`` resolved).

    :param sampled: one point of the space (nested like it)
    :param base: the resolved hyperparameters the overrides go on (for n_envs / n_steps when the
        space has no ``rollout``)
    """
    out = {k: v for k, v in sampled.items() if k not in DERIVED_KEYS}
    if "rollout" in sampled:
        out["n_envs"], out["n_steps"] = parse_rollout(sampled["rollout"])
    if "minibatches" in sampled:
        size = int(out.get("n_envs", base.get("n_envs", 1))) * int(out.get("n_steps", base.get("n_steps", 2048)))
        out["batch_size"] = max(size // int(sampled["minibatches"]), 2)
    return out


def check_space(algo: str, space: Mapping[str, Any], base: Mapping[str, Any], where: str) -> None:
    """Every key is one ``algo`` accepts, and every (rollout, minibatches) pair splits evenly."""
    point: dict[str, Any] = {}
    for key, spec in leaves(space):
        (kind, args), = spec.items()
        parts = key.split(".")
        holder = point
        for part in parts[:-1]:
            holder = holder.setdefault(part, {})
        holder[parts[-1]] = args[0]
    try:
        validate_hyperparams(algo, merge(base, to_hyperparams(point, base)))
    except ExperimentError as exc:
        raise ExperimentError(f"{where}: {exc}") from None
    rollouts = space.get("rollout", {}).get("choice") or [f"{base.get('n_envs', 1)}x{base.get('n_steps', 2048)}"]
    for rollout, minibatches in itertools.product(rollouts, space.get("minibatches", {}).get("choice", [1])):
        n_envs, n_steps = parse_rollout(rollout)
        if (n_envs * n_steps) % int(minibatches) or n_envs * n_steps // int(minibatches) < 2:
            raise ExperimentError(f"{where}: rollout {rollout} does not split into {minibatches} minibatches")


def _default(cls: type, key: str) -> Any:
    """The default of ``key`` in the first ``__init__`` along ``cls``'s MRO that names it, else ``None``."""
    for klass in cls.__mro__:
        init = vars(klass).get("__init__")
        if init is None:
            continue
        param = inspect.signature(init).parameters.get(key)
        if param is not None:
            return None if param.default is param.empty else param.default
    return None


def preset_value(algo: str, key: str, base: Mapping[str, Any]) -> Any:
    """What a run of ``algo`` with hyperparameters ``base`` uses for the space key ``key``
    (dotted for ``policy_kwargs``; ``rollout`` and ``minibatches`` derived): the value in ``base``,
    else the preset's own keyword, else the constructor's default (``None`` where there is none)."""
    spec = get_spec(algo)
    if key in DERIVED_KEYS:
        n_envs = int(base.get("n_envs", 1))
        n_steps = int(base.get("n_steps", _default(spec.algo_class, "n_steps")))
        if key == "rollout":
            return f"{n_envs}x{n_steps}"
        batch = int(base.get("batch_size", _default(spec.algo_class, "batch_size")))
        return n_envs * n_steps // batch if (n_envs * n_steps) % batch == 0 else None
    if key.startswith("policy_kwargs."):
        name = key.split(".", 1)[1]
        kwargs = {**spec.policy_kwargs, **(base.get("policy_kwargs") or {})}
        return kwargs[name] if name in kwargs else _default(spec.policy_class, name)
    kwargs = {**spec.algo_kwargs, **base}
    return kwargs[key] if key in kwargs else _default(spec.algo_class, key)


def _fit(key: str, spec: Mapping[str, Any], value: Any) -> tuple[Any, str | None]:
    """``(nearest, why)``: ``value`` as the distribution ``spec`` holds it and ``None``, or, for a
    value outside the space, the nearest end of a range (``None`` for a choice or a non-number) and why."""
    (kind, args), = spec.items()
    if kind == "choice":
        match = [v for v in args if v == value or str(v) == str(value)]
        return (match[0], None) if match else (None, f"{key}={value!r} is not one of {args}")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None, f"{key}={value!r} is not a number"
    low, high = args
    nearest = min(max(value, low), high)
    nearest = int(round(nearest)) if kind in ("int", "logint") else nearest
    return (nearest, None) if nearest == value else (nearest, f"{key}={value!r} lies outside [{low}, {high}]")


def start_points(algo: str, env: str, space: Mapping[str, Any], base: Mapping[str, Any],
                 path: str | Path | None = None) -> tuple[list[tuple[str, dict[str, Any]]], list[str]]:
    """The points a search of ``algo`` on ``env`` trains before it samples: the preset's own
    settings (``base``, the hyperparameters a plain train.py run resolves), then each ``start:``
    point of the space file's env section, its missing keys taken from the preset's point.

    :param space: the space searched (:func:`load_space` after :func:`fix_keys`): a key it does not
        hold is not part of any point
    :return: ``(label, {dotted key: value})`` per point, and notes on the preset's point: a value
        outside a range is tried at the range's nearest end; one that is not one of a choice drops it
    :raises ExperimentError: a ``start:`` point with a key the space file does not search, or a value
        outside it (a key that ``space`` lacks because ``--hyperparams`` fixes it is left out, with a note)
    """
    where = Path(path) if path else SEARCH_DIR / f"{algo}.yml"
    specs = dict(leaves(space))
    notes: list[str] = []
    preset: dict[str, Any] | None = {}
    for key, spec in specs.items():
        nearest, why = _fit(key, spec, preset_value(algo, key, base))
        if why:
            notes.append(f"the preset's settings: {why}" + ("" if nearest is None else f"; tried as {nearest!r}"))
        if preset is not None:
            preset = None if nearest is None else {**preset, key: nearest}
    points = [] if preset is None else [("preset", preset)]
    if preset is None:
        notes.append("the preset's settings are not a point of this space; the search starts at its start: points")
    searched = dict(leaves(load_space(algo, env, path)))
    given = _section(algo, env, path).get(START_KEY) or []
    if not isinstance(given, list) or not all(isinstance(p, Mapping) for p in given):
        raise ExperimentError(f"{where}: {env}: {START_KEY} must be a list of mappings of the space's keys")
    for k, point in enumerate(given, 1):
        full = dict(preset or {})
        for key, value in flatten(point).items():
            if key not in searched:
                raise ExperimentError(f"{where}: {env}: start point {k}: {key} is not searched "
                                      f"(the space: {', '.join(searched)})")
            if key not in specs:  # fixed (--hyperparams): the fixed value wins
                notes.append(f"start {k}: {key} is fixed, not {value!r}")
                continue
            full[key], why = _fit(key, specs[key], value)
            if why:
                raise ExperimentError(f"{where}: {env}: start point {k}: {why}")
        missing = sorted(set(specs) - set(full))
        if missing:
            raise ExperimentError(f"{where}: {env}: start point {k} needs {', '.join(missing)} "
                                  "(the preset's settings are not a point of this space)")
        points.append((f"start {k}", full))
    return points, notes
