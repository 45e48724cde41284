"""What a sweep leaves in its folder: the summary table and, for a search, the best configuration.

``summary.md`` / ``summary.csv``: one row per trial (config, status, final return = its last
evaluation, env-steps/s, wall time, run folder; in a search also where its point came from: the
preset's settings, a ``start:`` point of the space file, or Optuna, from ``start_points.yml``).
``curves.png``: every trial's evaluations against env steps, labelled by its point (needs matplotlib).
``best.yml``: the best finished trial's resolved hyperparameters (its ``config.yml``) as a
section that ``train.py -conf`` reads; the same result as ``--hyperparams`` pairs is in the
file's header and in :attr:`Best.command`.
"""

from __future__ import annotations

import csv
import math
import shlex
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from ray.tune import Result, ResultGrid

from sb3_rpmat.experiment.evaluations import Run, load_run, steps_label
from sb3_rpmat.experiment.sweep.space import flatten
from sb3_rpmat.experiment.sweep.trial import STATE_FILE, format_pairs, read_state


@dataclass
class Row:
    """One trial of the summary."""

    trial: str
    config: str
    status: str
    timesteps: int | None
    final_return: float | None
    steps_per_s: float | None
    wall_s: float | None
    run_dir: str | None
    origin: str = ""  # a search's: "preset", "start <k>" or "sampled"; a grid's: ""


def trial_name(config: Mapping[str, Any], trial_id: str) -> str:
    """``rpmat_order_game_s0_00003``: algo, env, seed and the trial's number."""
    return f"{config.get('algo')}_{config.get('env')}_s{config.get('seed')}_{trial_id.rsplit('_', 1)[-1]}"


def describe(config: Mapping[str, Any]) -> str:
    """``algo env seed`` and, in a search, the sampled values: ``rpmat order_game seed 0 learning_rate=3.1e-04``."""
    words = [str(config.get("algo")), str(config.get("env")), f"seed {config.get('seed')}"]
    for key, value in flatten(config.get("hp") or {}).items():
        words.append(f"{key}={value:.3g}" if isinstance(value, float) else f"{key}={value}")
    return " ".join(words)


def _status(result: Result, interrupted: bool) -> str:
    metrics = result.metrics or {}
    if result.error is not None:
        return "error"
    if metrics.get("finished"):
        return "finished"
    if not metrics:
        return "not run"
    # in a stopped sweep, a trial that ASHA had already stopped stays "stopped early"
    run_dir = metrics.get("run_dir")
    state = read_state(Path(run_dir)) if run_dir else None
    return "interrupted" if interrupted and (state or {}).get("status") != "stopped" else "stopped early"


def results_of(grid: ResultGrid) -> list[Result]:
    """The grid's results as a list (a ResultGrid is indexed, not iterable by type)."""
    return [grid[i] for i in range(len(grid))]


STARTS_FILE = "start_points.yml"


def write_starts(points: Sequence[tuple[str, Mapping[str, Any]]], folder: Path) -> Path:
    """``start_points.yml``: the points a search trains first, ``{label: {dotted key: value}}``."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / STARTS_FILE
    path.write_text(yaml.safe_dump({label: dict(point) for label, point in points}, sort_keys=False))
    return path


def read_starts(folder: Path) -> dict[str, dict[str, Any]]:
    """What :func:`write_starts` wrote (empty if nothing was)."""
    path = folder / STARTS_FILE
    return (yaml.safe_load(path.read_text()) or {}) if path.is_file() else {}


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        return isinstance(a, (int, float)) and isinstance(b, (int, float)) and math.isclose(a, b, rel_tol=1e-9)
    return a == b


def origin(hp: Mapping[str, Any], starts: Mapping[str, Mapping[str, Any]]) -> str:
    """The label of the start point equal to the sampled ``hp`` (nested), else ``"sampled"``."""
    flat = flatten(hp)
    for label, point in starts.items():
        if set(point) == set(flat) and all(_same(point[k], flat[k]) for k in point):
            return label
    return "sampled"


def rows(results: Iterable[Result], interrupted: bool = False,
         starts: Mapping[str, Mapping[str, Any]] | None = None) -> list[Row]:
    """The summary rows, in trial order (a search's start points first); ``interrupted``: the sweep
    was stopped (unfinished trials go on later); ``starts``: a search's start points (:func:`read_starts`)."""
    out = []
    for result in results:
        metrics = result.metrics or {}
        ret = metrics.get("eval_return")
        out.append(Row(
            trial=trial_name(result.config or {}, str(metrics.get("trial_id") or Path(result.path).name)),
            config=describe(result.config or {}),
            status=_status(result, interrupted), timesteps=metrics.get("timesteps"),
            final_return=float(ret) if ret is not None and math.isfinite(ret) else None,
            steps_per_s=metrics.get("env_steps_per_s"), wall_s=metrics.get("wall_s"), run_dir=metrics.get("run_dir"),
            origin="" if starts is None else origin((result.config or {}).get("hp") or {}, starts),
        ))
    first = {label: k for k, label in enumerate(starts or {})}
    return sorted(out, key=lambda r: (first.get(r.origin, len(first)), r.trial.rsplit("_", 1)[-1]))


def _fmt(value: float | int | None, spec: str) -> str:
    return "–" if value is None else format(value, spec)


def markdown(table: Sequence[Row]) -> str:
    search = any(r.origin for r in table)
    lines = ["| trial |" + (" from |" if search else "") + " config | status | steps | final return | env-steps/s "
             "| wall time (s) | run folder |", "|---|---|---|---|---|---|---|---|" + ("---|" if search else "")]
    for r in table:
        lines.append(f"| {r.trial} |" + (f" {r.origin} |" if search else "") + f" {r.config} | {r.status} "
                     f"| {_fmt(r.timesteps, 'd')} | {_fmt(r.final_return, '.3f')} | {_fmt(r.steps_per_s, '.0f')} "
                     f"| {_fmt(r.wall_s, '.1f')} | {r.run_dir or '–'} |")
    return "\n".join(lines) + "\n"


def write(table: Sequence[Row], folder: Path) -> Path:
    """``summary.md`` and ``summary.csv`` in ``folder``; returns the markdown file."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "summary.md").write_text(markdown(table))
    with open(folder / "summary.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["trial", "config", "status", "timesteps", "final_return", "env_steps_per_s", "wall_s",
                         "run_dir", "origin"])
        for r in table:
            writer.writerow([r.trial, r.config, r.status, r.timesteps, r.final_return, r.steps_per_s, r.wall_s,
                             r.run_dir, r.origin])
    return folder / "summary.md"


def trial_curves(table: Sequence[Row]) -> list[tuple[Row, Run]]:
    """The trials whose run folder has evaluations, each with its :class:`~sb3_rpmat.analysis.report.Run`."""
    out = []
    for row in table:
        if row.run_dir and (Path(row.run_dir) / "evaluations.npz").is_file():
            run = load_run(Path(row.run_dir))
            if len(run.timesteps):
                out.append((row, run))
    return out


def plot_trials(table: Sequence[Row], folder: Path) -> Path | None:
    """``curves.png``: one line per trial (the preset's and the start points' dashed, a trial that
    ASHA stopped ending in a cross); ``None`` without matplotlib or evaluations."""
    try:
        from matplotlib.figure import Figure
        from matplotlib.ticker import FuncFormatter, MaxNLocator
    except ImportError:
        return None
    curves = trial_curves(table)
    if not curves:
        return None
    fig = Figure(figsize=(7, 4.5))
    ax = fig.subplots()
    for row, run in curves:
        point = " ".join(row.config.split()[4:])  # what the trial sampled, after "algo env seed N"
        label = f"{row.trial.rsplit('_', 1)[-1]} {row.origin + ': ' if row.origin else ''}{point}".strip()
        line = ax.plot(run.timesteps, run.values, linestyle="--" if row.origin not in ("", "sampled") else "-",
                       linewidth=1.2, marker=".", label=label)[0]
        if row.status == "stopped early":
            ax.plot(run.timesteps[-1:], run.values[-1:], marker="x", color=line.get_color())
    ax.set_xlabel("env steps")
    ax.xaxis.set_major_locator(MaxNLocator(6))
    ax.xaxis.set_major_formatter(FuncFormatter(steps_label))
    ax.set_ylabel("evaluation return")
    ax.set_title(f"{folder.name}: {len(curves)} trials (x: stopped early)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.savefig(folder / "curves.png", dpi=120, bbox_inches="tight")  # the legend sits right of the axes
    return folder / "curves.png"


@dataclass
class Best:
    """The best finished trial of a search."""

    path: Path  # best.yml
    trial: str
    final_return: float
    config: dict[str, Any]  # the trial's config.yml
    command: list[str]  # train.py arguments that reproduce it with --hyperparams


def _trial_config(result: Result, metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The trial's ``config.yml``, from its last Tune checkpoint (else from its run folder)."""
    if result.checkpoint is not None:
        with result.checkpoint.as_directory() as folder:
            return yaml.safe_load((Path(folder) / "config.yml").read_text())
    run_dir = Path(metrics["run_dir"])
    assert (run_dir / STATE_FILE).is_file()
    return yaml.safe_load((run_dir / "config.yml").read_text())


def write_best(results: Iterable[Result], folder: Path, sweep: str) -> Best | None:
    """``best.yml``: the best finished trial's hyperparameters as a ``<env>:`` section (``None``: none finished)."""
    done = [(r, r.metrics) for r in results if r.error is None and r.metrics and r.metrics.get("finished")
            and r.metrics.get("eval_return") is not None and math.isfinite(r.metrics["eval_return"])]
    if not done:
        return None
    best, metrics = max(done, key=lambda rm: rm[1]["eval_return"])
    config = _trial_config(best, metrics)
    hp = dict(config["hyperparams"])
    if config.get("env_kwargs"):
        hp["env_kwargs"] = config["env_kwargs"]
    algo, env, seed = config["algo"], config["env"], config["seed"]
    path = folder / "best.yml"
    command = ["--algo", algo, "--env", env, "--seed", str(seed), "--hyperparams", *format_pairs(config["hyperparams"])]
    if config.get("env_kwargs"):
        command += ["--env-kwargs", *format_pairs(config["env_kwargs"])]
    header = [
        f"# Best trial of the search {sweep}: {metrics['trial_id']}, final return "
        f"{metrics['eval_return']:.4g} at {metrics.get('timesteps')} steps, run folder "
        f"{metrics.get('run_dir')}.",
        "# Its resolved hyperparameters (config.yml) as a section of a hyperparameter file:",
        f"#   python train.py --algo {algo} --env {env} --seed {seed} -conf {path}",
        "# or, the same with --hyperparams:",
        "#   " + shlex.join(["python", "train.py", *command]),
    ]
    path.write_text("\n".join(header) + "\n" + yaml.safe_dump({env: hp}, sort_keys=False))
    return Best(path, str(metrics["trial_id"]), float(metrics["eval_return"]), config, command)
