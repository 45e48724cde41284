"""A run folder's evaluations read back: :class:`Run` (``evaluations.npz`` and ``config.yml``).

What ``EvalCallback`` saved over a run, as one score per evaluation: the mean return, or with
``metric="success"`` the mean success (SMAX's win, GRF's score; :data:`~sb3_rpmat.experiment.vec_env.SUCCESS_KEYS`),
or with ``metric="sampled"`` the mean success of the same evaluations played with sampled actions
(runs trained with ``eval_sampled``, :class:`~sb3_rpmat.experiment.callbacks.SampledEvaluation`).
The report (:mod:`sb3_rpmat.analysis.report`) and the sweep's summary read runs through here.
Runs are found by their ``evaluations.npz``; the algorithm, env and seed come from
``config.yml`` when present, else from the folder names ``<algo>/<env>_<k>``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import yaml

#: evaluations whose mean is a run's final score
LAST_N = 5


#: the scores a run can be read by, with their names in tables and axis labels
METRICS = {"return": "return", "success": "success rate", "sampled": "success rate with sampled actions"}
#: the ``evaluations.npz`` array each metric reads (not the env info keys of ``loading.METRIC_KEYS``)
METRIC_ARRAYS = {"return": "results", "success": "successes", "sampled": "sampled_successes"}
#: the metrics that are rates in [0, 1] (tables give the steps to a level for them)
RATES = ("success", "sampled")


@dataclass
class Run:
    """One run's evaluation history."""

    path: Path
    algo: str
    env: str
    seed: int | None
    timesteps: np.ndarray  # (T,)
    values: np.ndarray  # (T,) mean score (return or success) of each evaluation

    def final(self, last: int = LAST_N) -> float:
        """Mean of the last ``last`` evaluations (all of them when there are fewer)."""
        return float(np.mean(self.last(last)))

    def last(self, last: int = LAST_N) -> np.ndarray:
        """The last ``last`` evaluation scores (all of them when there are fewer)."""
        return self.values[-last:]

    def steps_to(self, level: float) -> int | None:
        """The env steps of the first evaluation scoring ``level`` or more; ``None`` if none did."""
        hits = np.flatnonzero(self.values >= level)
        return int(self.timesteps[hits[0]]) if len(hits) else None


def load_run(path: Path, metric: str = "return") -> Run:
    """Read one run folder (``evaluations.npz`` plus ``config.yml`` if there).

    :param metric: ``"return"`` (``results``), ``"success"`` (``successes``) or ``"sampled"`` (``sampled_successes``)
    """
    path = Path(path)
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
    key = METRIC_ARRAYS[metric]
    with np.load(path / "evaluations.npz") as data:
        if key not in data.files:
            why = "the env reports no win or score"
            if metric == "sampled":
                why = "the run was trained without eval_sampled, or " + why
            raise FileNotFoundError(f"{path / 'evaluations.npz'} has no {key} ({why})")
        timesteps = np.asarray(data["timesteps"], dtype=np.int64)
        results = np.asarray(data[key], dtype=float)
    values = results.reshape(len(timesteps), -1).mean(axis=1) if len(timesteps) else np.zeros(0)
    config: dict = {}
    if (path / "config.yml").is_file():
        config = yaml.safe_load((path / "config.yml").read_text()) or {}
    env = config.get("env") or path.name.rsplit("_", 1)[0]
    return Run(path, config.get("algo") or path.parent.name, env, config.get("seed"), timesteps, values)


def split_label(path: str | Path) -> tuple[str | None, Path]:
    """``"LABEL=PATH"`` -> ``("LABEL", PATH)``; a plain path -> ``(None, path)``.

    A label names the runs below ``PATH`` in the report in place of their algorithm, so that
    settings of one preset (``hard=logs/hard/rpmat soft=logs/soft/rpmat``) are compared side by side.
    """
    text = str(path)
    label, sep, rest = text.partition("=")
    if sep and label and "/" not in label and not Path(text).exists():
        return label, Path(rest)
    return None, Path(text)


def find_runs(paths: Iterable[str | Path], metric: str = "return") -> list[Run]:
    """Every run folder at or below ``paths`` (a run folder, ``logs/<algo>`` or ``logs/``; each may be
    given as ``LABEL=PATH``, see :func:`split_label`)."""
    found: dict[Path, Run] = {}
    for label, root in map(split_label, paths):
        if not root.exists():
            raise FileNotFoundError(f"{root} not found")
        for npz in sorted([root / "evaluations.npz"] if (root / "evaluations.npz").is_file()
                          else root.rglob("evaluations.npz")):
            run = load_run(npz.parent, metric)
            if label is not None:
                run = replace(run, algo=label)
            if len(run.timesteps):
                found[npz.parent.resolve()] = run
    if not found:
        raise FileNotFoundError(f"no evaluations.npz under {', '.join(map(str, paths))}")
    return list(found.values())


def steps_label(x: float, _pos: object = None) -> str:
    """Axis label for a step count: 150000 -> ``150k``, 2000000 -> ``2M``."""
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if abs(x) >= scale:
            return f"{x / scale:g}{suffix}"
    return f"{x:g}"
