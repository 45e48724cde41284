"""Compare update layouts on a GRF scenario: greedy evaluations and training returns per window of steps.

Each ``label=folder`` names a run folder (or a results copy of one) holding ``evaluations.npz`` and
the training envs' ``<i>.monitor.csv`` files. For every window of ``--window`` env steps up to
``--until``: the greedy evaluation at the window's end (score rate and mean return of its
episodes) and the mean return of the training episodes that ended inside the window (every
episode of every env, placed by the env steps taken when it ended: the sum of the lengths of the
episodes the envs had finished by then). Training episodes are many more than the 32 of an
evaluation, so their mean moves less from one window to the next.

Runs trained with ``--eval-sampled`` (GRF's default) add two columns: the score rate of the same
evaluation played with sampled actions, and the share of the window's training episodes that
scored (a return above :data:`GOAL_RETURN`).

    python experiments/grf_calibration.py mat_1mb_clip0.05=results/grf_3v1_calibration/seeds/mat_1mb_clip0.05/mat_s0 \\
        mat_4mb_clip0.2=results/grf_3v1_calibration/seeds/mat_4mb_clip0.2/mat_s0 --out results/grf_3v1_calibration
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

#: a training episode's return above this means a goal: the goal's +1 on top of the checkpoint
#: rewards (at most 1 without a goal; a goal collects the checkpoints not yet passed)
GOAL_RETURN = 1.5


def training_episodes(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, returns)`` of the training episodes, in the order they ended (by wall time).

    A run resumed before Monitors kept the run's clock restarted ``t`` at 0 in every file: each
    restart (a drop of ``t`` in a file) then starts a segment, shifted by the latest ``t`` of the
    segment before in any file.
    """
    files = sorted(folder.glob("*.monitor.csv"))
    if not files:
        raise SystemExit(f"{folder}: no <i>.monitor.csv files (the training envs' episodes)")
    per_file: list[list[tuple[int, float, float, int]]] = []  # (segment, t, return, length)
    for path in files:
        with path.open() as f:
            next(f)  # the JSON header line
            rows_, segment, last = [], 0, -1.0
            for r in csv.DictReader(f):
                t = float(r["t"])
                segment += t < last
                last = t
                rows_.append((segment, t, float(r["r"]), int(r["l"])))
        per_file.append(rows_)
    n_segments = 1 + max((row[0] for rows_ in per_file for row in rows_), default=0)
    ends_at = [max((row[1] for rows_ in per_file for row in rows_ if row[0] == k), default=0.0)
               for k in range(n_segments)]
    offsets = np.concatenate([[0.0], np.cumsum(ends_at)[:-1]])
    ends = sorted((offsets[seg] + t, ret, length) for rows_ in per_file for seg, t, ret, length in rows_)
    lengths = np.array([e[2] for e in ends])
    return np.cumsum(lengths), np.array([e[1] for e in ends])


def rows(folder: Path, window: int, until: int) -> list[dict[str, float]]:
    evals = np.load(folder / "evaluations.npz")
    steps, returns = training_episodes(folder)
    out = []
    for end in range(window, until + 1, window):
        at = np.flatnonzero(evals["timesteps"] == end)
        inside = (steps > end - window) & (steps <= end)
        row = {"step": end, "train_return": float(returns[inside].mean()) if inside.any() else float("nan"),
               "train_episodes": int(inside.sum()), "eval_score": float("nan"), "eval_return": float("nan"),
               "sampled_score": float("nan"),
               "train_goals": float((returns[inside] > GOAL_RETURN).mean()) if inside.any() else float("nan")}
        if len(at):
            i = int(at[0])
            row["eval_return"] = float(evals["results"][i].mean())
            if "successes" in evals:
                row["eval_score"] = float(evals["successes"][i].mean())
            if "sampled_successes" in evals and len(evals["sampled_successes"]) == len(evals["timesteps"]):
                row["sampled_score"] = float(evals["sampled_successes"][i].mean())
        out.append(row)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="label=run folder")
    p.add_argument("--window", type=int, default=50_000)
    p.add_argument("--until", type=int, default=300_000)
    p.add_argument("--out", type=Path, default=None, help="folder for calibration.md / .csv")
    args = p.parse_args()
    table: dict[str, list[dict[str, float]]] = {}
    for spec in args.runs:
        label, sep, path = spec.partition("=")
        if not sep:
            raise SystemExit(f"expected label=folder, got {spec!r}")
        table[label] = rows(Path(path), args.window, args.until)
    # the columns: with sampled evaluations, also their score and the training episodes' goals
    sampled = any(not np.isnan(r["sampled_score"]) for t in table.values() for r in t)
    keys = ["eval_score", "sampled_score", "eval_return", "train_return", "train_goals"] if sampled \
        else ["eval_score", "eval_return", "train_return"]
    names = {"eval_score": "eval score", "sampled_score": "sampled score", "eval_return": "eval return",
             "train_return": "train return", "train_goals": "train goals"}
    head = "| step | " + " | ".join(f"{lb}: " + ", ".join(names[k] for k in keys) for lb in table) + " |"
    lines = [head, "|---|" + "---|" * len(table)]
    for i in range(len(next(iter(table.values())))):
        cells = [", ".join(f"{t[i][k]:.3f}" for k in keys) for t in table.values()]
        lines.append(f"| {next(iter(table.values()))[i]['step'] // 1000}k | " + " | ".join(cells) + " |")
    means = [", ".join(f"{np.nanmean([r[k] for r in t]):.3f}" for k in keys) for t in table.values()]
    lines.append("| mean | " + " | ".join(means) + " |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "calibration.md").write_text(text + "\n")
        with (args.out / "calibration.csv").open("w", newline="") as f:
            w = csv.writer(f)
            extra = ["sampled_score", "train_goals"] if sampled else []
            w.writerow(["label", "step", "eval_score", "eval_return", "train_return", "train_episodes", *extra])
            for label, t in table.items():
                for r in t:
                    w.writerow([label, r["step"], r["eval_score"], r["eval_return"], r["train_return"],
                                r["train_episodes"], *(r[k] for k in extra)])


if __name__ == "__main__":
    main()
