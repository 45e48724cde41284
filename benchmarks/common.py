"""Shared helpers of the speed benchmarks: arguments, interleaved timing, the table and the JSON.

Every benchmark compares variants *inside one run*: the variants take turns (the order rotates
each round) and the statistic is the median over rounds, so that load from other processes on a
shared machine hits all of them alike. Ratios are medians of per-round ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = Path(__file__).resolve().parent / "results"
if str(ROOT) not in sys.path:  # the env registry lives next to the package, not inside it
    sys.path.insert(0, str(ROOT))

_LOAD_AT_START = list(os.getloadavg())

#: the table every benchmark prints; extra columns go after these
COLUMNS = ("algorithm", "n_agents", "batch", "ms/call", "env-steps/s", "ratio")
#: ``--clock`` of the scripts that take it: wall time, or the calling thread's CPU time, which other
#: users' load hardly moves (valid with one torch thread and no worker processes: all the work
#: is then in the calling thread)
CLOCKS: dict[str, Callable[[], float]] = {"wall": time.perf_counter, "cpu": time.thread_time}


def parser(description: str) -> argparse.ArgumentParser:
    """An argument parser with the options every benchmark takes."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--device", default="cpu", help="torch device: cpu (default) or cuda")
    p.add_argument("--quick", action="store_true", help="fewer rounds: a smoke run in seconds")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1: as the targets are stated)")
    p.add_argument("--out", default=None, help="JSON file (default results/<name>.json; none with --quick; '' skips)")
    return p


def preset(spec: str) -> tuple[str, dict[str, Any]]:
    """``"rpmat:history_len=2"`` -> ``("rpmat", {"history_len": 2})``: a preset
    name and policy keyword arguments over its defaults (integers, floats or strings)."""
    name, _, rest = spec.partition(":")
    kwargs: dict[str, Any] = {}
    for pair in filter(None, rest.split(",")):
        key, _, text = pair.partition("=")
        value: Any = text
        for cast in (int, float):
            try:
                value = cast(text)
                break
            except ValueError:
                pass
        kwargs[key] = value
    return name, kwargs


def setup(args: argparse.Namespace) -> th.device:
    """Apply ``--threads`` and check ``--device``."""
    th.set_num_threads(args.threads)
    device = th.device(args.device)
    if device.type == "cuda" and not th.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is visible to torch here; run with --device cpu")
    return device


def synchronize(device: th.device) -> None:
    if device.type == "cuda":
        th.cuda.synchronize(device)


def machine() -> dict[str, Any]:
    """What the numbers were measured on."""
    info: dict[str, Any] = {
        "python": platform.python_version(),
        "torch": th.__version__,
        "platform": platform.platform(),
        "nproc": os.cpu_count(),
        "torch_threads": th.get_num_threads(),
        "load_average_at_start": _LOAD_AT_START,  # 1, 5, 15 min; other users share the cores
        "load_average_at_end": list(os.getloadavg()),
    }
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        fields = dict(line.split(":", 1) for line in lscpu.splitlines() if ":" in line)
        info["cpu"] = fields.get("Model name", "").strip()
        info["cpus"] = fields.get("CPU(s)", "").strip()
        info["threads_per_core"] = fields.get("Thread(s) per core", "").strip()
    except (OSError, subprocess.CalledProcessError):
        info["cpu"] = platform.processor()
    if th.cuda.is_available():
        info["cuda_device"] = th.cuda.get_device_name(0)
    return info


def interleaved(
    variants: dict[str, Callable[[], Any]],
    rounds: int,
    calls: int = 1,
    warmup: int = 2,
    clock: Callable[[], float] = time.perf_counter,
) -> dict[str, np.ndarray]:
    """Seconds per call of each variant, one sample per round.

    Each round runs every variant ``calls`` times back to back; the order of the variants
    rotates from round to round. ``clock``: wall time, or one of :data:`CLOCKS`.

    :return: ``name -> (rounds,)`` seconds per call
    """
    names = list(variants)
    for name in names:
        for _ in range(warmup):
            variants[name]()
    times = {name: np.zeros(rounds) for name in names}
    for r in range(rounds):
        shift = r % len(names)
        for name in names[shift:] + names[:shift]:
            fn = variants[name]
            start = clock()
            for _ in range(calls):
                fn()
            times[name][r] = (clock() - start) / calls
    return times


def median_ratio(num: np.ndarray, den: np.ndarray) -> float:
    """Median over rounds of ``num / den`` (each round's pair ran seconds apart)."""
    return float(np.median(np.asarray(num) / np.asarray(den)))


def fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        if abs(value) >= 1000:
            return f"{value:,.0f}"
        if abs(value) >= 100:
            return f"{value:.1f}"
        return f"{value:.3f}" if abs(value) < 10 else f"{value:.2f}"
    return str(value)


def print_table(rows: Sequence[dict[str, Any]], extra: Sequence[str] = ()) -> None:
    """Print ``rows`` with the standard columns, then ``extra`` ones."""
    columns = [*COLUMNS, *extra]
    cells = [[fmt(row.get(c)) for c in columns] for row in rows]
    widths = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(columns)]
    print("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(columns, widths))))
    for r in cells:
        print("  ".join(v.ljust(w) if i == 0 else v.rjust(w) for i, (v, w) in enumerate(zip(r, widths))))


def check(name: str, value: float, limit: float, at_least: bool = False) -> dict[str, Any]:
    """A target: ``value <= limit`` (or ``>=`` with ``at_least``), printed and returned."""
    passed = value >= limit if at_least else value <= limit
    sign = ">=" if at_least else "<="
    print(f"  target {name}: {value:.3f} {sign} {limit} -> {'PASS' if passed else 'MISS'}")
    return {"name": name, "value": value, "limit": limit, "at_least": at_least, "passed": bool(passed)}


def write_json(name: str, args: argparse.Namespace, payload: dict[str, Any]) -> Path | None:
    """Write ``payload`` plus the machine and the command line to ``benchmarks/results/<name>.json``.

    A run on another device writes ``<name>_<device>.json``; a ``--quick`` run writes nothing
    unless ``--out`` names a file (a smoke run must not replace the reference numbers).
    """
    if args.out == "" or (args.quick and args.out is None):
        return None
    suffix = "" if args.device == "cpu" else f"_{th.device(args.device).type}"
    out = Path(args.out) if args.out else RESULTS_DIR / f"{name}{suffix}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    document = {
        "benchmark": name,
        "command": " ".join(["python", *sys.argv]),
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": machine(),
        **payload,
    }
    out.write_text(json.dumps(document, indent=2, default=float) + "\n")
    print(f"wrote {out.relative_to(ROOT) if out.is_relative_to(ROOT) else out}")
    return out
