"""Statistics over runs for the comparison report: final scores, IQM and its interval, steps to a
success rate, probabilities of improvement (:mod:`sb3_rpmat.analysis.report` says what each is)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from sb3_rpmat.analysis import report_stats
from sb3_rpmat.analysis.report_stats import pooled_iqm_ci
from sb3_rpmat.experiment.evaluations import LAST_N, Run, steps_label

#: The success rate whose first reach the report times (the "steps to 0.8" of the SMAX tables).
REACH = 0.8
#: Other levels by env name prefix: GRF's score rate is timed to 0.5, as its published curves are read.
REACH_BY_PREFIX = {"grf_": 0.5}


def reach_level(env: str) -> float:
    """The success rate whose first reach is timed on ``env``: :data:`REACH` unless
    :data:`REACH_BY_PREFIX` names another for its prefix."""
    return next((level for prefix, level in REACH_BY_PREFIX.items() if env.startswith(prefix)), REACH)


def levels_label(envs: Iterable[str]) -> str:
    """The timed level of these envs for a header: ``"0.8"``, or ``"level"`` where they differ."""
    levels = sorted({reach_level(env) for env in envs})
    return f"{levels[0]:g}" if len(levels) == 1 else "level"


def iqm(scores: np.ndarray, axis: int = -1) -> np.ndarray:
    """Interquartile mean: drop ``int(0.25 n)`` scores at each end, average the rest (scipy's ``trim_mean``)."""
    scores = np.sort(np.asarray(scores, dtype=float), axis=axis)
    n = scores.shape[axis]
    cut = int(0.25 * n)
    return np.take(scores, np.arange(cut, n - cut), axis=axis).mean(axis=axis)


def align(runs: Sequence[Run]) -> tuple[np.ndarray, np.ndarray]:
    """Curves on a common grid: the evaluation steps of the shortest run (others interpolated).

    :return: ``(grid (T,), values (n_runs, T))``
    """
    grid = min((r.timesteps for r in runs), key=len)
    values = np.stack([np.interp(grid, r.timesteps, r.values) for r in runs])
    return grid, values


@dataclass
class Row:
    """One (env, algorithm) line of the table."""

    env: str
    algo: str
    n_runs: int
    steps: tuple[int, int]  # smallest and largest final evaluation step
    mean: float
    std: float
    iqm: float | None
    ci: tuple[float, float] | None
    short: bool  # some run has fewer than LAST_N evaluations
    scores: list[float]
    reach: list[int | None]  # each run's steps to the env's level (reach_level, Run.steps_to)
    budgets: list[int] = field(default_factory=list)  # each run's last evaluation step


def summarize(runs: Sequence[Run], last: int = LAST_N, min_runs_iqm: int = 3, n_boot: int = 2000,
              seed: int = 0) -> list[Row]:
    """One :class:`Row` per (env, algorithm), sorted by env then algorithm."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for run in runs:
        groups.setdefault((run.env, run.algo), []).append(run)
    rows = []
    for (env, algo), members in sorted(groups.items()):
        scores = np.array([r.final(last) for r in members])
        estimate: float | None = None
        ci: tuple[float, float] | None = None
        if len(scores) >= min_runs_iqm:
            estimate, ci = pooled_iqm_ci([r.last(last) for r in members], n_boot, seed=seed)
        last_steps = [int(r.timesteps[-1]) for r in members]
        rows.append(Row(
            env, algo, len(scores), (min(last_steps), max(last_steps)),
            float(scores.mean()), float(scores.std()), estimate, ci,
            any(len(r.values) < last for r in members), scores.tolist(),
            [r.steps_to(reach_level(env)) for r in members], last_steps,
        ))
    return rows


def mean_steps_label(steps: float) -> str:
    """A mean step count, short (:func:`steps_label`), rounded to thousands from 1,000 on."""
    return steps_label(steps if steps < 1e3 else round(steps, -3))


def reach_text(reach: Sequence[int | None]) -> str:
    """``"312k (3/3)"``: the mean steps to the level over the runs that reached it, and how many did."""
    hit = [x for x in reach if x is not None]
    if not hit:
        return f"— (0/{len(reach)})"
    steps = float(np.mean(hit))
    return f"{mean_steps_label(steps)} ({len(hit)}/{len(reach)})"


def capped_reach(reach: Sequence[int | None], budgets: Sequence[int]) -> tuple[float, bool]:
    """The mean steps to the level over every run, a run that never reached it counting at its
    last evaluation step (a restricted mean: a lower bound where some run did not reach it).

    :return: ``(mean, some run did not reach it)``
    """
    if len(reach) != len(budgets) or not reach:
        raise ValueError(f"one budget per run: {len(reach)} runs, {len(budgets)} budgets")
    steps = [budget if hit is None else hit for hit, budget in zip(reach, budgets)]
    return float(np.mean(steps)), any(hit is None for hit in reach)


def capped_reach_text(reach: Sequence[int | None], budgets: Sequence[int]) -> str:
    """``"758k"``, or ``"≥ 758k"`` where some run never reached the level (:func:`capped_reach`)."""
    steps, censored = capped_reach(reach, budgets)
    return ("≥ " if censored else "") + mean_steps_label(steps)


@dataclass
class Improvement:
    """The probability that a run of ``algo`` ends above a run of ``other`` on ``env``."""

    env: str
    algo: str
    other: str
    n_runs: tuple[int, int]  # runs of algo, runs of other
    probability: float
    ci: tuple[float, float]
    #: ``P(a run of algo first reaches the env's level sooner than a run of other)`` and its CI, for the success rate
    sooner: tuple[float, tuple[float, float]] | None = None


def sooner_scores(runs: Sequence[Run], horizon: int) -> np.ndarray:
    """Each run's steps to its env's level (:func:`reach_level`), negated so that sooner is higher,
    with a run that had not reached it by ``horizon`` (the shorter budget of the two sides compared)
    counted at ``horizon``: two runs that both missed it tie."""
    steps = []
    for run in runs:
        hit = run.steps_to(reach_level(run.env))
        steps.append(horizon if hit is None or hit > horizon else hit)
    return -np.asarray(steps, dtype=float)


def final_scores(runs: Sequence[Run], env: str, last: int) -> dict[str, np.ndarray]:
    """The final scores of ``env``'s runs per algorithm (sorted by name), each of shape ``(runs,)``."""
    algos = sorted({r.algo for r in runs if r.env == env})
    return {algo: np.array([r.final(last) for r in runs if r.env == env and r.algo == algo]) for algo in algos}


#: Names a preset was saved under in older run folders (the committed results keep them).
FORMER_NAMES: dict[str, tuple[str, ...]] = {"rpmat": ("rpmat_recurrent",)}


def reference_name(algos: Iterable[str], reference: str) -> str | None:
    """``reference`` if it is among ``algos``, else a present former name of it
    (:data:`FORMER_NAMES`: ``rpmat_recurrent`` for ``rpmat``), else ``None``."""
    present = set(algos)
    names = [reference, *FORMER_NAMES.get(reference, ())]
    return next((name for name in names if name in present), None)


def improvements(runs: Sequence[Run], reference: str = "rpmat", last: int = LAST_N, min_runs: int = 3,
                 n_boot: int = 2000, seed: int = 0, timed: bool = False) -> list[Improvement]:
    """``P(reference > other)`` on each env, for every other algorithm with ``min_runs`` runs (as the
    reference), on the runs' final scores (:func:`sb3_rpmat.analysis.report_stats.improvement`).

    :param timed: also ``P(reference reaches the level sooner)`` (:func:`sooner_scores`; the success rate)
    """
    out = []
    for env in sorted({r.env for r in runs}):
        finals = final_scores(runs, env, last)
        algo = reference_name(finals, reference)
        if algo is None or len(finals[algo]) < min_runs:
            continue
        mine = [r for r in runs if r.env == env and r.algo == algo]
        for other in sorted(set(finals) - {algo}):
            if len(finals[other]) >= min_runs:
                prob, ci = report_stats.improvement(finals[algo], finals[other], n_boot, seed=seed)
                sooner = None
                if timed:
                    theirs = [r for r in runs if r.env == env and r.algo == other]
                    horizon = min(int(r.timesteps[-1]) for r in mine + theirs)
                    sooner = report_stats.improvement(sooner_scores(mine, horizon), sooner_scores(theirs, horizon),
                                                      n_boot, seed=seed)
                out.append(Improvement(env, algo, other, (len(finals[algo]), len(finals[other])), prob, ci, sooner))
    return out
