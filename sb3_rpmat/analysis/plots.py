"""The comparison report's figures: learning curves, performance profiles, order and role diagnostics.

Each uses matplotlib's ``Figure`` without pyplot, which leaves the user's backend alone (the
``plots`` extra).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_rpmat.analysis import published as published_curves
from sb3_rpmat.analysis import report_stats
from sb3_rpmat.analysis.liveness_report import LIVENESS_PLOTTED, LivenessGroups, liveness_curves
from sb3_rpmat.analysis.scores import align, final_scores
from sb3_rpmat.experiment.evaluations import LAST_N, METRICS, Run, steps_label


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
        for curve, marker in zip(published_curves.for_runs(runs, env, metric) if published else [], "osD^v"):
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
        finals = final_scores(runs, env, last)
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
