"""Reading back the order and role diagnostics a training run logged.

The diagnostics themselves (``order/...`` and ``roles/...``: what each tag means) are
:mod:`sb3_rpmat.common.liveness`, which the rollout logs once per rollout; this module reads them
back from a run folder (:func:`read_liveness`) and keeps them as ``liveness.csv``
(:func:`save_liveness`), which the comparison report tabulates.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from sb3_rpmat.common.liveness import (  # noqa: F401  (re-exported: the diagnostics' public home was here)
    ACTIVE_SHARE,
    LivenessRecorder,
    liveness,
    order_liveness,
    role_information_terms,
    role_liveness,
)

#: the file :func:`save_liveness` writes, in the layout of SB3's ``progress.csv``; where a folder has
#: it, :func:`read_liveness` reads it in place of the TensorBoard events
LIVENESS_CSV = "liveness.csv"
#: the env-step column of SB3's ``progress.csv`` and of :data:`LIVENESS_CSV`
STEP_COLUMN = "time/total_timesteps"


def read_liveness(run_dir: str | Path) -> dict[str, np.ndarray]:
    """The ``order/`` and ``roles/`` diagnostics a training run logged, as ``(steps, values)`` per tag.

    Reads the run folder's SB3 ``progress.csv`` and :data:`LIVENESS_CSV` where there are, and,
    unless it has :data:`LIVENESS_CSV`, its TensorBoard events (``tb_<j>/``, every resume in turn;
    they need the ``tensorboard`` package). A folder with none of them gives ``{}``.

    :return: ``{tag: array (k, 2)}`` with columns (env steps, value), sorted by env steps
    """
    run_dir = Path(run_dir)
    rows: dict[str, dict[int, float]] = {}
    for path in (run_dir / "progress.csv", run_dir / LIVENESS_CSV):
        if not path.exists():
            continue
        with path.open(newline="") as handle:
            for record in csv.DictReader(handle):
                step = record.get(STEP_COLUMN)
                for key, text in record.items():
                    if step and key.startswith(("order/", "roles/")) and text not in ("", None):
                        rows.setdefault(key, {})[int(float(step))] = float(text)
    event_dirs = [] if (run_dir / LIVENESS_CSV).exists() else sorted(
        {p.parent for p in run_dir.glob("**/events.out.tfevents.*")})
    if event_dirs:
        try:
            from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
        except ImportError:
            raise ImportError("reading TensorBoard events needs tensorboard: pip install tensorboard") from None
        for folder in event_dirs:
            events = EventAccumulator(str(folder), size_guidance={"scalars": 0})
            events.Reload()
            for tag in events.Tags().get("scalars", []):
                if tag.startswith(("order/", "roles/")):
                    rows.setdefault(tag, {}).update({int(e.step): float(e.value) for e in events.Scalars(tag)})
    return {tag: np.array(sorted(values.items()), dtype=np.float64).reshape(-1, 2) for tag, values in rows.items()}


def save_liveness(run_dir: str | Path, out_dir: str | Path | None = None) -> Path | None:
    """Write a run's logged diagnostics (:func:`read_liveness`) as :data:`LIVENESS_CSV` (a
    :data:`STEP_COLUMN` column, then one per tag, a row per logged env step) into ``out_dir``
    (default: the run folder), so that a results folder keeps them without the TensorBoard events.

    :return: the file written, or ``None`` when the run logged no diagnostics
    """
    series = read_liveness(run_dir)
    if not series:
        return None
    table: dict[int, dict[str, str]] = {}
    for tag, values in series.items():
        for step, value in values:
            table.setdefault(int(step), {STEP_COLUMN: str(int(step))})[tag] = f"{value:.6g}"
    path = Path(out_dir if out_dir is not None else run_dir) / LIVENESS_CSV
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=[STEP_COLUMN, *sorted(series)])
        writer.writeheader()
        writer.writerows(table[step] for step in sorted(table))
    return path
