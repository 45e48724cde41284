"""The order and role diagnostics of the comparison report: each (env, algorithm)'s logged
diagnostics (:mod:`sb3_rpmat.analysis.liveness`) as a table and as curves over training."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from sb3_rpmat.analysis import liveness
from sb3_rpmat.experiment.evaluations import LAST_N, Run

#: the diagnostics (:mod:`sb3_rpmat.analysis.liveness`) the report tabulates, with their column heads
LIVENESS_COLUMNS = {
    "order/entropy_share": "order entropy / log n!",
    "order/first_prob": "P(first agent)",
    "order/greedy_share": "sampled = greedy",
    "roles/usage_entropy_share": "role usage entropy / log d",
    "roles/active": "roles ≥ 5%",
    "roles/info_share": "role information / log d",
    "roles/purity": "role purity",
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
              "log d (0: one role), the roles holding at least 5% of alive agent-steps (these two on the "
              "Gumbel-perturbed role vectors), and on the noise-free role distributions p the mutual information "
              "between role and agent-step, H(E p) - E H(p), as a share of log d (0: roles that only the noise "
              "tells apart) and each agent's largest mean role probability (1/d: no agent keeps a role)."]
    return "\n".join(lines)


#: the diagnostics :func:`plot_liveness` draws over training, with their axis labels
LIVENESS_PLOTTED = {
    "order/entropy_share": "order entropy / log n!",
    "order/first_prob": "P(first agent)",
    "roles/usage_entropy_share": "role usage entropy / log d",
    "roles/active": "roles ≥ 5% of agent-steps",
    "roles/info_share": "role information / log d",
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
