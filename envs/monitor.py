"""Monitor files of a run that resumes: the clock their ``t`` column counts from."""

from __future__ import annotations

import json
from pathlib import Path


def run_clock_start(path: str | Path) -> float | None:
    """The ``t_start`` in a Monitor file's JSON header line (``None``: no such file or header).

    A resumed run appends to its ``<i>.monitor.csv``; its Monitors start their clock there, so
    ``t`` keeps counting from the run's first start and the episodes stay in order by ``t``.
    """
    try:
        with open(path) as f:
            first = f.readline()
        return float(json.loads(first[1:])["t_start"]) if first.startswith("#") else None
    except (OSError, ValueError, KeyError, TypeError):
        return None
