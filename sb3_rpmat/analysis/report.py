"""Comparison report over many run folders (algorithms x seeds), following the paper's protocol.

* Final performance of a run = the mean of its last 5 evaluations (each evaluation = the mean
  return over its episodes); per (env, algorithm): mean +/- std over runs (seeds), the std
  being the population std (``np.std``, ddof 0).
* IQM (interquartile mean, rliable's ``aggregate_iqm``) of the last 5 evaluations of every run
  pooled (3 seeds give 15 scores, so the trimming means something; over 3 per-run finals it
  would be the plain mean), with rliable's stratified bootstrap 95% confidence interval, which
  resamples whole runs (a run's evaluations are not independent of each other), where there are
  at least ``min_runs_iqm`` runs (:mod:`sb3_rpmat.analysis.report_stats`).
* Probability of improvement of the reference algorithm (``rpmat``) over each other algorithm of
  an env: ``P(X > Y)`` for the final scores of one run of each, with its 95% interval (rliable),
  where both have at least ``min_runs_iqm`` runs.
* Performance profiles: for each env, the fraction of each algorithm's runs whose final score
  exceeds a threshold, against the threshold, with 95% bands (rliable's score distributions).
* Order and role diagnostics (:mod:`sb3_rpmat.analysis.liveness`) of the runs that logged them
  (their ``liveness.csv`` or TensorBoard events): the last 5 logged rollouts of each run, and
  the same diagnostics over training, averaged over each algorithm's runs (``liveness.png``).
* Learning curves: the mean evaluation score over runs against env steps, with a bootstrap 95%
  confidence band of that mean, one panel per env; where papers published curves for the env
  (:mod:`sb3_rpmat.analysis.published`), their points up to the runs' last step are drawn beside them (grey)
  and listed under the table.

The score is the evaluation return, or with ``metric="success"`` the success rate that
``EvalCallback`` saves as ``successes`` (train.py maps SMAX's ``won`` and GRF's ``score`` to it):
the paper's SMAC win rate and GRF score rate.

A labels file (:func:`read_label_notes`: a CSV of ``label,description``) says what each label
runs; the report then opens with that table, so that a reader of ``report.md`` alone knows which
label is a preset's current settings and which an older layout or an ablation.

Runs are found by their ``evaluations.npz`` (written by ``EvalCallback``); the algorithm, env
and seed come from ``config.yml`` when present, else from the folder names
``<algo>/<env>_<k>``.
"""

from __future__ import annotations

import csv
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sb3_rpmat.analysis import liveness, report_stats
from sb3_rpmat.analysis import published as published_curves
from sb3_rpmat.analysis.report_stats import pooled_iqm_ci

LAST_N = 5
METRICS = {"return": "return", "success": "success rate"}
#: The success rate whose first reach the report times (the "steps to 0.8" of the SMAX tables).
REACH = 0.8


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

    :param metric: ``"return"`` (``results``) or ``"success"`` (``successes``)
    """
    path = Path(path)
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
    key = "results" if metric == "return" else "successes"
    with np.load(path / "evaluations.npz") as data:
        if key not in data.files:
            raise FileNotFoundError(f"{path / 'evaluations.npz'} has no {key} (the env reports no win or score)")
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


def read_label_notes(path: str | Path) -> dict[str, str]:
    """``{label: description}`` from a CSV whose header is ``label,description``.

    :raises ValueError: another header, an empty label or a label given twice
    """
    path = Path(path)
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows or [cell.strip() for cell in rows[0]] != ["label", "description"]:
        got = ",".join(rows[0]) if rows else "nothing"
        raise ValueError(f"{path}: the first line must be 'label,description', got {got}")
    notes: dict[str, str] = {}
    for line, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue
        if len(row) != 2 or not row[0].strip():
            raise ValueError(f"{path}, line {line}: expected a label and a description, got {row}")
        label = row[0].strip()
        if label in notes:
            raise ValueError(f"{path}, line {line}: label {label!r} is given twice")
        notes[label] = row[1].strip()
    return notes


def label_table(runs: Sequence[Run], notes: dict[str, str]) -> str:
    """What each of the runs' labels runs (``notes``), one row per label with its number of runs;
    a label the notes leave out shows ``—``."""
    counts = Counter(run.algo for run in runs)
    lines = ["| label | runs | what it runs |", "|---|---|---|"]
    lines += [f"| `{label}` | {counts[label]} | {notes.get(label, '—')} |" for label in sorted(counts)]
    return "\n".join(lines)


# -------------------------------------------------------------------------------- statistics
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
    reach: list[int | None]  # each run's steps to REACH (Run.steps_to)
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
            [r.steps_to(REACH) for r in members], last_steps,
        ))
    return rows


def mean_steps_label(steps: float) -> str:
    """A mean step count, short (:func:`steps_label`), rounded to thousands from 1,000 on."""
    return steps_label(steps if steps < 1e3 else round(steps, -3))


def reach_text(reach: Sequence[int | None]) -> str:
    """``"312k (3/3)"``: the mean steps to :data:`REACH` over the runs that reached it, and how many did."""
    hit = [x for x in reach if x is not None]
    if not hit:
        return f"— (0/{len(reach)})"
    steps = float(np.mean(hit))
    return f"{mean_steps_label(steps)} ({len(hit)}/{len(reach)})"


def capped_reach(reach: Sequence[int | None], budgets: Sequence[int]) -> tuple[float, bool]:
    """The mean steps to :data:`REACH` over every run, a run that never reached it counting at its
    last evaluation step (a restricted mean: a lower bound where some run did not reach it).

    :return: ``(mean, some run did not reach it)``
    """
    if len(reach) != len(budgets) or not reach:
        raise ValueError(f"one budget per run: {len(reach)} runs, {len(budgets)} budgets")
    steps = [budget if hit is None else hit for hit, budget in zip(reach, budgets)]
    return float(np.mean(steps)), any(hit is None for hit in reach)


def capped_reach_text(reach: Sequence[int | None], budgets: Sequence[int]) -> str:
    """``"758k"``, or ``"≥ 758k"`` where some run never reached :data:`REACH` (:func:`capped_reach`)."""
    steps, censored = capped_reach(reach, budgets)
    return ("≥ " if censored else "") + mean_steps_label(steps)


def markdown_table(rows: Sequence[Row], last: int = LAST_N, metric: str = "return") -> str:
    """The paper-style table: final score mean +/- std over seeds, and IQM [95% CI]; for the success
    rate also the steps until the evaluations first reach :data:`REACH`."""
    name = METRICS[metric]
    timed = metric == "success"
    head = f"| env | algorithm | runs | steps | final {name} (mean ± std) | IQM [95% CI] |"
    lines = [head + (f" steps to {REACH:g} (runs reaching) | steps to {REACH:g}, all runs |" if timed else ""),
             "|---|---|---|---|---|---|" + ("---|---|" if timed else "")]
    for r in rows:
        steps = f"{r.steps[0]:,}" if r.steps[0] == r.steps[1] else f"{r.steps[0]:,}–{r.steps[1]:,}"
        iqm_text = "—" if r.iqm is None else f"{r.iqm:.3f} [{r.ci[0]:.3f}, {r.ci[1]:.3f}]"  # type: ignore[index]
        final = f"{r.mean:.3f} ± {r.std:.3f}{' †' if r.short else ''}"
        line = f"| {r.env} | {r.algo} | {r.n_runs} | {steps} | {final} | {iqm_text} |"
        lines.append(line + (f" {reach_text(r.reach)} | {capped_reach_text(r.reach, r.budgets)} |" if timed else ""))
    lines += ["", f"Final {name} of a run = mean of its last {last} evaluations; ± is the std over runs (ddof 0). "
              f"IQM = interquartile mean of the runs' last {last} evaluations pooled, with rliable's stratified "
              "bootstrap 95% CI (percentile) over resampled runs (shown from 3 runs)."]
    if timed:
        lines.append(f"Steps to {REACH:g} = env steps of a run's first evaluation at {REACH:g} or more, averaged "
                     "over the runs that got there; all runs: averaged over every run, one that never got there "
                     "counting at its last evaluation step (≥: a lower bound).")
    if any(r.short for r in rows):
        lines.append(f"† some runs have fewer than {last} evaluations: their final {name} averages all they have.")
    return "\n".join(lines)


@dataclass
class Improvement:
    """The probability that a run of ``algo`` ends above a run of ``other`` on ``env``."""

    env: str
    algo: str
    other: str
    n_runs: tuple[int, int]  # runs of algo, runs of other
    probability: float
    ci: tuple[float, float]
    #: ``P(a run of algo first reaches REACH sooner than a run of other)`` and its CI, for the success rate
    sooner: tuple[float, tuple[float, float]] | None = None


def sooner_scores(runs: Sequence[Run], horizon: int) -> np.ndarray:
    """Each run's steps to :data:`REACH`, negated so that sooner is higher, with a run that had not
    reached it by ``horizon`` (the shorter budget of the two sides compared) counted at ``horizon``:
    two runs that both missed it tie."""
    steps = []
    for run in runs:
        hit = run.steps_to(REACH)
        steps.append(horizon if hit is None or hit > horizon else hit)
    return -np.asarray(steps, dtype=float)


def _finals(runs: Sequence[Run], env: str, last: int) -> dict[str, np.ndarray]:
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

    :param timed: also ``P(reference reaches REACH sooner)`` (:func:`sooner_scores`; the success rate)
    """
    out = []
    for env in sorted({r.env for r in runs}):
        finals = _finals(runs, env, last)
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


def improvement_table(items: Sequence[Improvement], last: int = LAST_N) -> str:
    """Markdown: one line per (env, other algorithm); "" when there is nothing to compare."""
    if not items:
        return ""
    timed = any(i.sooner is not None for i in items)
    lines = ["| env | algorithm | vs | runs | P(algorithm > vs) [95% CI] |"
             + (f" P(algorithm reaches {REACH:g} sooner) [95% CI] |" if timed else ""),
             "|---|---|---|---|---|" + ("---|" if timed else "")]
    for i in items:
        line = (f"| {i.env} | {i.algo} | {i.other} | {i.n_runs[0]} vs {i.n_runs[1]} | "
                f"{i.probability:.2f} [{i.ci[0]:.2f}, {i.ci[1]:.2f}] |")
        if timed:
            line += " — |" if i.sooner is None else f" {i.sooner[0]:.2f} [{i.sooner[1][0]:.2f}, {i.sooner[1][1]:.2f}] |"
        lines.append(line)
    lines += ["", f"Probability of improvement: the chance that a run of the algorithm ends above a run of the "
              f"other (final = mean of the last {last} evaluations; ties count one half), with rliable's "
              "stratified bootstrap 95% CI (runs of each resampled independently; shown from 3 runs each). "
              "0.5 = no difference."]
    if timed:
        lines.append(f"Reaching {REACH:g} sooner: the same on each run's steps to its first evaluation at {REACH:g} or "
                     "more, up to the shorter budget of the two; two runs that both missed it by then tie.")
    return "\n".join(lines)


#: the diagnostics (:mod:`sb3_rpmat.analysis.liveness`) the report tabulates, with their column heads
LIVENESS_COLUMNS = {
    "order/entropy_share": "order entropy / log n!",
    "order/first_prob": "P(first agent)",
    "order/greedy_share": "sampled = greedy",
    "roles/usage_entropy_share": "role usage entropy / log d",
    "roles/active": "roles ≥ 5%",
}


LivenessGroups = dict[tuple[str, str], list[dict[str, np.ndarray]]]


def liveness_groups(runs: Sequence[Run]) -> LivenessGroups:
    """Each (env, algorithm)'s runs' logged diagnostics (:func:`sb3_rpmat.analysis.liveness.read_liveness`),
    the runs that logged none left out."""
    groups: LivenessGroups = {}
    for run in runs:
        series = liveness.read_liveness(run.path)
        if series:
            groups.setdefault((run.env, run.algo), []).append(series)
    return groups


def liveness_table(runs: Sequence[Run], last: int = LAST_N, groups: LivenessGroups | None = None) -> str:
    """Whether the order and the roles were alive in training: per (env, algorithm) whose runs
    logged diagnostics, the mean over runs of each diagnostic's last ``last`` logged rollouts
    ("" when no run has any). ``groups``: :func:`liveness_groups` of ``runs``, if already read."""
    groups = liveness_groups(runs) if groups is None else groups
    if not groups:
        return ""
    lines = ["| env | algorithm | runs | " + " | ".join(LIVENESS_COLUMNS.values()) + " |",
             "|---|---|---|" + "---|" * len(LIVENESS_COLUMNS)]
    for (env, algo), members in sorted(groups.items()):
        cells = []
        for tag in LIVENESS_COLUMNS:
            values = [float(np.mean(m[tag][-last:, 1])) for m in members if tag in m and len(m[tag])]
            cells.append(f"{np.mean(values):.3g}" if values else "—")
        lines.append(f"| {env} | {algo} | {len(members)} | " + " | ".join(cells) + " |")
    lines += ["", f"Order and role diagnostics of the training rollouts, each the mean of a run's last {last} "
              "logged rollouts, averaged over runs: order entropy as a share of log n! (1: uniform orders), "
              "the mean probability of the most likely first agent (1/n: no preference), the share of steps "
              "whose sampled order is the greedy one, the entropy of the mean role assignment as a share of "
              "log d (0: one role), and the roles holding at least 5% of alive agent-steps."]
    return "\n".join(lines)


#: the diagnostics :func:`plot_liveness` draws over training, with their axis labels
LIVENESS_PLOTTED = {
    "order/entropy_share": "order entropy / log n!",
    "order/first_prob": "P(first agent)",
    "roles/usage_entropy_share": "role usage entropy / log d",
    "roles/active": "roles ≥ 5% of agent-steps",
}


def liveness_curves(runs: Sequence[Run], tags: Iterable[str] = LIVENESS_PLOTTED, groups: LivenessGroups | None = None
                    ) -> dict[tuple[str, str], dict[str, tuple[np.ndarray, np.ndarray, int]]]:
    """Each (env, algorithm)'s logged diagnostics over training, averaged over its runs.

    A run's series is interpolated onto the steps of the group's first run that carries the tag,
    within the range every such run covers (the runs of one setting log at the same steps).
    ``groups``: :func:`liveness_groups` of ``runs``, if already read.

    :return: ``{(env, algo): {tag: (steps, mean over runs, number of runs)}}``; groups and tags
        that no run logged are left out
    """
    groups = liveness_groups(runs) if groups is None else groups
    curves: dict[tuple[str, str], dict[str, tuple[np.ndarray, np.ndarray, int]]] = {}
    for key, members in sorted(groups.items()):
        for tag in tags:
            have = [m[tag] for m in members if tag in m and len(m[tag])]
            if not have:
                continue
            low, high = max(h[0, 0] for h in have), min(h[-1, 0] for h in have)
            grid = have[0][:, 0][(have[0][:, 0] >= low) & (have[0][:, 0] <= high)]
            if not len(grid):
                continue
            mean = np.mean([np.interp(grid, h[:, 0], h[:, 1]) for h in have], axis=0)
            curves.setdefault(key, {})[tag] = (grid, mean, len(have))
    return curves


def plot_liveness(runs: Sequence[Run], path: str | Path, groups: LivenessGroups | None = None) -> Path | None:
    """Whether the order and the roles stayed alive over training: one row of panels per
    diagnostic of :data:`LIVENESS_PLOTTED`, one column per env, a line per algorithm (the mean of its
    runs, :func:`liveness_curves`), the entropy shares' uniform level (1) dotted.

    :return: the figure written, or ``None`` when no run logged diagnostics (nothing is written)
    """
    curves = liveness_curves(runs, groups=groups)
    if not curves:
        return None
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise ImportError("the diagnostics plot needs matplotlib: pip install -e .[plots]") from None
    from matplotlib.lines import Line2D
    from matplotlib.ticker import FuncFormatter, MaxNLocator
    env_names = sorted({env for env, _ in curves})
    tags = list(LIVENESS_PLOTTED)
    fig = Figure(figsize=(5.5 * len(env_names), 2.6 * len(tags)))
    axes = fig.subplots(len(tags), len(env_names), squeeze=False, sharex="col")
    for col, env in enumerate(env_names):
        algos = [algo for group_env, algo in curves if group_env == env]
        color = {algo: f"C{k % 10}" for k, algo in enumerate(algos)}  # one colour per algorithm in every panel
        for row, tag in enumerate(tags):
            ax = axes[row, col]
            for algo in algos:
                if tag in curves[env, algo]:
                    grid, mean, _ = curves[env, algo][tag]
                    ax.plot(grid, mean, color=color[algo])
            if tag in ("order/entropy_share", "roles/usage_entropy_share"):
                ax.axhline(1.0, color="0.5", linestyle=":", linewidth=1)  # uniform orders / every role equally
            if row == 0:
                ax.set_title(env)
            if col == 0:
                ax.set_ylabel(LIVENESS_PLOTTED[tag], fontsize=9)
            ax.grid(alpha=0.3)
            ax.xaxis.set_major_locator(MaxNLocator(6))
            ax.xaxis.set_major_formatter(FuncFormatter(steps_label))
            if row == 0:
                runs_of = {a: max(count for _, _, count in curves[env, a].values()) for a in algos}
                ax.legend(handles=[Line2D([], [], color=color[a], label=f"{a} ({runs_of[a]})") for a in algos],
                          fontsize=8)
        axes[-1, col].set_xlabel("env steps")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return Path(path)


def _published(runs: Sequence[Run], env: str, metric: str) -> list[published_curves.Curve]:
    """The published curves of ``env`` up to the last step its runs reached (returns only)."""
    steps = [float(r.timesteps[-1]) for r in runs if r.env == env]
    return published_curves.within(env, max(steps) * 1.02) if metric == "return" and steps else []


def published_table(runs: Sequence[Run], metric: str = "return") -> str:
    """Markdown: the published returns of the runs' envs at the steps the runs reached ("" if none)."""
    lines: list[str] = []
    for env in sorted({r.env for r in runs}):
        curves = _published(runs, env, metric)
        if not curves:
            continue
        steps = sorted({step for c in curves for step, _ in c.points})
        source = "read off the papers' plots, ≈ ±200; `sb3_rpmat/analysis/published.py`"
        lines += ["", f"Published on {env} ({source}):", "",
                  "| algorithm | source | " + " | ".join(steps_label(x) for x in steps) + " |",
                  "|---|---|" + "---|" * len(steps)]
        for c in curves:
            at = dict(c.points)
            lines.append(f"| {c.algo} | {c.source} | "
                         + " | ".join(f"{at[x]:,.0f}" if x in at else "–" for x in steps) + " |")
    return "\n".join(lines[1:])


def steps_label(x: float, _pos: object = None) -> str:
    """Axis label for a step count: 150000 -> ``150k``, 2000000 -> ``2M``."""
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if abs(x) >= scale:
            return f"{x / scale:g}{suffix}"
    return f"{x:g}"


def _env_panels(runs: Sequence[Run], what: str) -> tuple[Any, np.ndarray, list[str]]:
    """A figure with one panel per env of ``runs``: ``(figure, axes (1, n_envs), env names)``.

    Uses matplotlib's ``Figure`` without pyplot, which leaves the user's backend alone.
    """
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise ImportError(f"{what} need matplotlib: pip install -e .[plots]") from None
    env_names = sorted({r.env for r in runs})
    fig = Figure(figsize=(5.5 * len(env_names), 4))
    return fig, fig.subplots(1, len(env_names), squeeze=False), env_names


def plot_curves(runs: Sequence[Run], path: str | Path, n_boot: int = 1000, seed: int = 0,
                metric: str = "return", published: bool = True) -> Path:
    """Learning curves: mean over runs and a bootstrap 95% band, one panel per env (with
    ``published``, the papers' curves up to the runs' last step, grey)."""
    fig, axes, env_names = _env_panels(runs, "the learning curves")
    from matplotlib.ticker import FuncFormatter, MaxNLocator
    rng = np.random.default_rng(seed)
    for ax, env in zip(axes[0], env_names):
        for algo in sorted({r.algo for r in runs if r.env == env}):
            grid, values = align([r for r in runs if r.env == env and r.algo == algo])
            mean = values.mean(axis=0)
            line = ax.plot(grid, mean, label=f"{algo} ({len(values)})")[0]
            if len(values) > 1:
                boot = values[rng.integers(len(values), size=(n_boot, len(values)))].mean(axis=1)  # (n_boot, T)
                low, high = np.quantile(boot, [0.025, 0.975], axis=0)
                ax.fill_between(grid, low, high, color=line.get_color(), alpha=0.2, linewidth=0)
        for curve, marker in zip(_published(runs, env, metric) if published else [], "osD^v"):
            xs, ys = zip(*curve.points)
            ax.plot(xs, ys, linestyle=":", marker=marker, color="0.35", markerfacecolor="none", label=curve.label)
        ax.set_title(env)
        ax.set_xlabel("env steps")
        ax.xaxis.set_major_locator(MaxNLocator(6))
        ax.xaxis.set_major_formatter(FuncFormatter(steps_label))
        ax.set_ylabel(f"evaluation {METRICS[metric]}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return Path(path)


def plot_profiles(runs: Sequence[Run], path: str | Path, last: int = LAST_N, n_boot: int = 2000, seed: int = 0,
                  metric: str = "return") -> Path:
    """Performance profiles: per env, the fraction of each algorithm's runs whose final score exceeds
    the threshold, with rliable's 95% bands."""
    fig, axes, env_names = _env_panels(runs, "the performance profiles")
    from matplotlib.ticker import PercentFormatter
    for ax, env in zip(axes[0], env_names):
        finals = _finals(runs, env, last)
        taus = report_stats.thresholds(list(finals.values()))
        profiles, bands = report_stats.performance_profile(finals, taus, n_boot, seed=seed)
        for algo, profile in profiles.items():
            line = ax.plot(taus, profile, drawstyle="steps-post", label=f"{algo} ({len(finals[algo])})")[0]
            ax.fill_between(taus, bands[algo][0], bands[algo][1], step="post", color=line.get_color(), alpha=0.12,
                            linewidth=0)
        ax.set_title(env)
        ax.set_xlabel(f"final {METRICS[metric]} τ (mean of the last {last} evaluations)")
        ax.set_ylabel(f"fraction of runs with final {METRICS[metric]} > τ")
        ax.yaxis.set_major_formatter(PercentFormatter(1.0))
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return Path(path)


def build_report(paths: Iterable[str | Path], out_dir: str | Path, last: int = LAST_N, min_runs_iqm: int = 3,
                 seed: int = 0, metric: str = "return", published: bool = True,
                 reference: str = "rpmat", label_notes: dict[str, str] | None = None
                 ) -> dict[str, Path | str | list | None]:
    """Write ``report.md``, ``learning_curves.png``, ``performance_profiles.png``, ``final_scores.csv``
    and, where runs logged order and role diagnostics, ``liveness.png`` into ``out_dir``.

    :param paths: run folders, or folders above them (``logs/``, ``logs/<algo>``)
    :param metric: ``"return"`` or ``"success"`` (win / score rate)
    :param published: draw and list the papers' curves for the envs that have them
    :param reference: the algorithm whose probability of improvement over the others is listed
    :param label_notes: ``{label: what it runs}`` (:func:`read_label_notes`): the report opens with them
    :return: ``{"markdown": text, "rows": rows, "improvements": list, "report": path, "curves": path,
        "profiles": path, "scores": path, "liveness": path or None}``
    """
    runs = find_runs(paths, metric)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = summarize(runs, last, min_runs_iqm, seed=seed)
    better = improvements(runs, reference, last, min_runs_iqm, seed=seed, timed=metric == "success")
    curves = plot_curves(runs, out / "learning_curves.png", seed=seed, metric=metric, published=published)
    profiles = plot_profiles(runs, out / "performance_profiles.png", last, seed=seed, metric=metric)
    scores = out / "final_scores.csv"
    with open(scores, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["env", "algo", "seed", "run", "evaluations", "last_step", f"final_last{last}",
                         f"steps_to_{REACH:g}"])
        for run in sorted(runs, key=lambda r: (r.env, r.algo, str(r.path))):
            reached = run.steps_to(REACH) if metric == "success" else None
            writer.writerow([run.env, run.algo, run.seed, run.path, len(run.values), int(run.timesteps[-1]),
                             f"{run.final(last):.6g}", "" if reached is None else reached])
    others = published_table(runs, metric) if published else ""
    better_text = improvement_table(better, last)
    groups = liveness_groups(runs)  # each run's diagnostics, read once for the table and the plot
    alive = liveness_table(runs, last, groups)
    alive_plot = plot_liveness(runs, out / "liveness.png", groups)
    if alive_plot is None:
        (out / "liveness.png").unlink(missing_ok=True)  # from an earlier report of other runs
    labels = [label_table(runs, label_notes), ""] if label_notes else []
    text = "\n".join(["# Comparison report", "", *labels, markdown_table(rows, last, metric), "",
                      *([better_text, ""] if better_text else []), *([alive, ""] if alive else []),
                      *([others, ""] if others else []),
                      f"![learning curves]({curves.name})", "", f"![performance profiles]({profiles.name})", "",
                      *([f"![order and role diagnostics]({alive_plot.name})", ""] if alive_plot else [])])
    report = out / "report.md"
    report.write_text(text)
    return {"markdown": text, "rows": rows, "improvements": better, "report": report, "curves": curves,
            "profiles": profiles, "scores": scores, "liveness": alive_plot}
