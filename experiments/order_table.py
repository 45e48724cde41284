"""Final greedy scores of the order-game runs: reward per step, leader-first rate, leader told by
the first actor, per preset (mean ± std over seeds), as Markdown and CSV.

    python experiments/order_table.py logs/paper/order_first --out results/order_first
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from envs.order_game import expected_rewards
from sb3_rpmat.analysis.orders import collect_order_stats, order_follows_the_leader
from sb3_rpmat.experiment import evaluate, load_run


def score_run(run_dir: Path, episodes: int) -> dict[str, float]:
    run = load_run(run_dir)
    venv = run.make_env(n_envs=8, seed=10_000)
    result = evaluate(run.model, venv, n_episodes=episodes)
    row = {"reward": float(result["returns"].mean() / result["lengths"].mean()), "leader_first": np.nan,
           "leader_told": np.nan, "order_follows_leader": np.nan}
    if hasattr(run.model.policy, "act"):
        stats = collect_order_stats(run.model, venv, episodes)
        row.update(leader_first=stats.leader_first_rate, leader_told=stats.leader_from_first_rate)
        if run.env_kwargs.get("reveal") == "first":
            kw = run.env_kwargs
            row["order_follows_leader"] = order_follows_the_leader(run.model, kw["n_agents"], kw["n_symbols"])
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", type=Path, help="folder holding <algo>/order_game_<k>/ run folders")
    parser.add_argument("--out", type=Path, required=True, help="where to write order_table.md / .csv")
    parser.add_argument("--episodes", type=int, default=64, help="greedy evaluation episodes per run")
    args = parser.parse_args()
    rows = []
    for algo_dir in sorted(p for p in args.root.iterdir() if p.is_dir()):
        for run_dir in sorted(algo_dir.glob("order_game_*")):
            if (run_dir / "order_game.zip").is_file():
                rows.append({"algo": algo_dir.name, "run": run_dir.name, **score_run(run_dir, args.episodes)})
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "order_table.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    config = load_run(next(args.root.glob("*/order_game_*"))).env_kwargs
    ref = expected_rewards(config["n_agents"], config["n_symbols"])
    lines = [f"Order game {config}: greedy play over {args.episodes} episodes per run, mean ± std over runs.",
             f"Reference: order-blind {ref['order_blind']:.3f}, fixed/random order with copying "
             f"{ref['fixed_order']:.4f}, leader first 1.", "",
             "| algorithm | runs | reward per step | leader first | leader told by first actor "
             "| order follows the step-0 leader |", "|---|---|---|---|---|---|"]
    for algo in dict.fromkeys(r["algo"] for r in rows):
        mine = [r for r in rows if r["algo"] == algo]
        cells = []
        for key in ("reward", "leader_first", "leader_told", "order_follows_leader"):
            values = np.array([r[key] for r in mine], dtype=float)
            cells.append("—" if np.isnan(values).all() else f"{np.nanmean(values):.3f} ± {np.nanstd(values):.3f}")
        lines.append(f"| {algo} | {len(mine)} | " + " | ".join(cells) + " |")
    (args.out / "order_table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
