"""Published MA-MuJoCo learning curves, read off the papers' plots (≈, about ±200), for reports.

:func:`sb3_rpmat.analysis.report.build_report` draws them beside the runs' curves and lists them at the
steps the runs reached, so a result here stands next to what the papers show. Only tasks set up
as here are listed: Ant 8x1 (HAPPO/HATRPO paper, the only published Ant 8x1 curves) and
HalfCheetah 6x1 with ``agent_obsk=0`` (MAT paper). HARL's Ant 4x2 curves are left out: every
agent there sees the full state, ours see their neighbourhood. Sources: docs/references.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sb3_rpmat.experiment.evaluations import Run


@dataclass(frozen=True)
class Curve:
    """One published curve: ``points`` are ``(env steps, return)``."""

    algo: str
    source: str
    points: tuple[tuple[int, float], ...]

    @property
    def label(self) -> str:
        return f"{self.algo}, {self.source} (≈)"


HAPPO_PAPER = "Kuba et al. 2022"
MAT_PAPER = "Wen et al. 2022"

#: env name -> published curves
PUBLISHED: dict[str, tuple[Curve, ...]] = {
    "ant8x1": (
        Curve("HATRPO", HAPPO_PAPER, ((1_000_000, 1100), (2_000_000, 2100), (5_000_000, 3700), (10_000_000, 4650))),
        Curve("HAPPO", HAPPO_PAPER, ((1_000_000, 1000), (2_000_000, 1000), (5_000_000, 1000), (10_000_000, 2300))),
        Curve("MAPPO", HAPPO_PAPER, ((1_000_000, 1000), (2_000_000, 1000), (5_000_000, 1000), (10_000_000, 880))),
    ),
    "halfcheetah6x1": (
        Curve("MAT", MAT_PAPER, ((1_000_000, 2000), (2_000_000, 5000), (5_000_000, 7600), (10_000_000, 9000))),
        Curve("MAPPO", MAT_PAPER, ((1_000_000, 1400), (2_000_000, 1900), (5_000_000, 2300), (10_000_000, 3500))),
        Curve("HAPPO", MAT_PAPER, ((1_000_000, 1300), (2_000_000, 2000), (5_000_000, 3300), (10_000_000, 4400))),
    ),
}


def within(env: str, max_steps: float) -> list[Curve]:
    """The published curves of ``env`` cut to the points at or before ``max_steps`` (curves with none dropped)."""
    out = []
    for curve in PUBLISHED.get(env, ()):
        points = tuple(p for p in curve.points if p[0] <= max_steps)
        if points:
            out.append(Curve(curve.algo, curve.source, points))
    return out


def for_runs(runs: Sequence[Run], env: str, metric: str) -> list[Curve]:
    """The published curves of ``env`` up to the last step its runs reached (returns only)."""
    steps = [float(r.timesteps[-1]) for r in runs if r.env == env]
    return within(env, max(steps) * 1.02) if metric == "return" and steps else []
