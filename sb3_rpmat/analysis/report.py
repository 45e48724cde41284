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

The parts, one module each: the runs (:mod:`sb3_rpmat.experiment.evaluations`), the statistics
(:mod:`sb3_rpmat.analysis.scores`, :mod:`sb3_rpmat.analysis.report_stats`), the diagnostics
(:mod:`sb3_rpmat.analysis.liveness_report`) and the figures (:mod:`sb3_rpmat.analysis.plots`);
this module writes the tables and the report, and offers the parts' names as well.

The score is the evaluation return, or with ``metric="success"`` the success rate that
``EvalCallback`` saves as ``successes`` (train.py maps SMAX's ``won`` and GRF's ``score`` to it):
the paper's SMAC win rate and GRF score rate, timed to 0.8 (GRF: 0.5, :func:`reach_level`); with
``metric="sampled"`` the same rate in the evaluations replayed with sampled actions (``--eval-sampled``).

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
from pathlib import Path

from sb3_rpmat.analysis import published as published_curves
from sb3_rpmat.analysis.liveness_report import (
    LIVENESS_COLUMNS,
    LIVENESS_PLOTTED,
    LivenessGroups,
    liveness_curves,
    liveness_groups,
    liveness_table,
)
from sb3_rpmat.analysis.plots import plot_curves, plot_liveness, plot_profiles
from sb3_rpmat.analysis.report_stats import pooled_iqm_ci
from sb3_rpmat.analysis.scores import (
    FORMER_NAMES,
    REACH,
    REACH_BY_PREFIX,
    Improvement,
    Row,
    align,
    capped_reach,
    capped_reach_text,
    final_scores,
    improvements,
    iqm,
    levels_label,
    mean_steps_label,
    reach_level,
    reach_text,
    reference_name,
    sooner_scores,
    summarize,
)
from sb3_rpmat.experiment.evaluations import LAST_N, METRICS, RATES, Run, find_runs, load_run, split_label, steps_label

__all__ = [
    "FORMER_NAMES", "LAST_N", "LIVENESS_COLUMNS", "LIVENESS_PLOTTED", "METRICS", "RATES", "REACH",
    "REACH_BY_PREFIX", "Improvement", "LivenessGroups", "Row", "Run", "align", "build_report", "capped_reach",
    "capped_reach_text", "find_runs", "final_scores", "improvement_table", "improvements", "iqm", "label_table",
    "liveness_curves", "liveness_groups", "levels_label", "liveness_table", "load_run", "markdown_table",
    "mean_steps_label", "plot_curves", "plot_liveness", "plot_profiles", "pooled_iqm_ci", "published_table",
    "reach_level", "reach_text", "read_label_notes", "reference_name", "sampled_runs", "sooner_scores",
    "split_label", "steps_label", "summarize",
]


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


def markdown_table(rows: Sequence[Row], last: int = LAST_N, metric: str = "return") -> str:
    """The paper-style table: final score mean +/- std over seeds, and IQM [95% CI]; for the success
    rate also the steps until the evaluations first reach the env's level (:func:`reach_level`:
    0.8, GRF's score rate 0.5)."""
    name = METRICS[metric]
    timed = metric in RATES
    level = levels_label(r.env for r in rows)
    head = f"| env | algorithm | runs | steps | final {name} (mean ± std) | IQM [95% CI] |"
    lines = [head + (f" steps to {level} (runs reaching) | steps to {level}, all runs |" if timed else ""),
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
        lines.append(f"Steps to {level} = env steps of a run's first evaluation at {level} or more, averaged "
                     "over the runs that got there; all runs: averaged over every run, one that never got there "
                     "counting at its last evaluation step (≥: a lower bound).")
        if level == "level":
            envs = sorted({r.env for r in rows})
            lines.append("Level = " + ", ".join(f"{reach_level(env):g} on {env}" for env in envs) + ".")
    if any(r.short for r in rows):
        lines.append(f"† some runs have fewer than {last} evaluations: their final {name} averages all they have.")
    return "\n".join(lines)


def improvement_table(items: Sequence[Improvement], last: int = LAST_N) -> str:
    """Markdown: one line per (env, other algorithm); "" when there is nothing to compare."""
    if not items:
        return ""
    timed = any(i.sooner is not None for i in items)
    level = levels_label(i.env for i in items)
    lines = ["| env | algorithm | vs | runs | P(algorithm > vs) [95% CI] |"
             + (f" P(algorithm reaches {level} sooner) [95% CI] |" if timed else ""),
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
        lines.append(f"Reaching {level} sooner: the same on each run's steps to its first evaluation at {level} or "
                     "more, up to the shorter budget of the two; two runs that both missed it by then tie.")
    return "\n".join(lines)


def published_table(runs: Sequence[Run], metric: str = "return") -> str:
    """Markdown: the published returns of the runs' envs at the steps the runs reached ("" if none)."""
    lines: list[str] = []
    for env in sorted({r.env for r in runs}):
        curves = published_curves.for_runs(runs, env, metric)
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


def build_report(paths: Iterable[str | Path], out_dir: str | Path, last: int = LAST_N, min_runs_iqm: int = 3,
                 seed: int = 0, metric: str = "return", published: bool = True,
                 reference: str = "rpmat", label_notes: dict[str, str] | None = None
                 ) -> dict[str, Path | str | list | None]:
    """Write ``report.md``, ``learning_curves.png``, ``performance_profiles.png``, ``final_scores.csv``
    and, where runs logged order and role diagnostics, ``liveness.png`` into ``out_dir``. With the
    success rate, where every run also has one with sampled actions (``--eval-sampled``), the report
    ends with that rate's table, probabilities and ``learning_curves_sampled.png``.

    :param paths: run folders, or folders above them (``logs/``, ``logs/<algo>``)
    :param metric: ``"return"``, ``"success"`` (win / score rate) or ``"sampled"`` (the same with sampled actions)
    :param published: draw and list the papers' curves for the envs that have them
    :param reference: the algorithm whose probability of improvement over the others is listed
    :param label_notes: ``{label: what it runs}`` (:func:`read_label_notes`): the report opens with them
    :return: ``{"markdown": text, "rows": rows, "improvements": list, "report": path, "curves": path,
        "profiles": path, "scores": path, "liveness": path or None, "sampled_curves": path or None}``
    """
    paths = list(paths)
    runs = find_runs(paths, metric)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = summarize(runs, last, min_runs_iqm, seed=seed)
    better = improvements(runs, reference, last, min_runs_iqm, seed=seed, timed=metric in RATES)
    curves = plot_curves(runs, out / "learning_curves.png", seed=seed, metric=metric, published=published)
    profiles = plot_profiles(runs, out / "performance_profiles.png", last, seed=seed, metric=metric)
    sampled = sampled_runs(paths) if metric == "success" else []
    finals_sampled = {run.path: run.final(last) for run in sampled}
    scores = out / "final_scores.csv"
    with open(scores, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["env", "algo", "seed", "run", "evaluations", "last_step", f"final_last{last}",
                         f"steps_to_{levels_label(r.env for r in runs)}"]
                        + ([f"final_sampled_last{last}"] if sampled else []))
        for run in sorted(runs, key=lambda r: (r.env, r.algo, str(r.path))):
            reached = run.steps_to(reach_level(run.env)) if metric in RATES else None
            writer.writerow([run.env, run.algo, run.seed, run.path, len(run.values), int(run.timesteps[-1]),
                             f"{run.final(last):.6g}", "" if reached is None else reached]
                            + ([f"{finals_sampled[run.path]:.6g}"] if sampled else []))
    others = published_table(runs, metric) if published else ""
    better_text = improvement_table(better, last)
    sampled_text: list[str] = []
    sampled_curves = out / "learning_curves_sampled.png"
    if sampled:
        plot_curves(sampled, sampled_curves, seed=seed, metric="sampled", published=False)
        sampled_better = improvement_table(improvements(sampled, reference, last, min_runs_iqm, seed=seed,
                                                        timed=True), last)
        sampled_text = ["## With sampled actions", "",
                        "The same evaluations played a second time with sampled actions (`--eval-sampled`): a "
                        "greedy policy can hold a score rate of 0 while its sampled actions score.", "",
                        markdown_table(summarize(sampled, last, min_runs_iqm, seed=seed), last, "sampled"), "",
                        *([sampled_better, ""] if sampled_better else []),
                        f"![learning curves, sampled actions]({sampled_curves.name})", ""]
    else:
        sampled_curves.unlink(missing_ok=True)  # from an earlier report of other runs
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
                      *([f"![order and role diagnostics]({alive_plot.name})", ""] if alive_plot else []),
                      *sampled_text])
    report = out / "report.md"
    report.write_text(text)
    return {"markdown": text, "rows": rows, "improvements": better, "report": report, "curves": curves,
            "profiles": profiles, "scores": scores, "liveness": alive_plot,
            "sampled_curves": sampled_curves if sampled else None}


def sampled_runs(paths: Iterable[str | Path]) -> list[Run]:
    """The runs below ``paths`` read by their success rate with sampled actions, or ``[]`` unless every
    run has one (runs trained with ``--eval-sampled`` on an env that reports a win or score)."""
    try:
        return find_runs(paths, "sampled")
    except FileNotFoundError:
        return []
