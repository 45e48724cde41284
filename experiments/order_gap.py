"""Does a run's order do anything? Greedy against sampled-order evaluation, and the order and role
diagnostics, per run folder.

For every run folder under the given roots (made by train.py, a learned or random order), the
final model is evaluated twice on the same env seeds with greedy actions: with its greedy order
(the paper's evaluation) and with its order sampled from the Plackett-Luce distribution that
training sampled from (``RPMATPolicy.set_sample_when_greedy(("order",))``). A policy whose order
carries nothing scores the same both ways; one that relies on its greedy order loses with the
sampled one, and one that training never showed its greedy order may gain. Beside the two scores:
the last logged training diagnostics (``order/entropy_share``, ``order/first_prob``,
``roles/info_share``; sb3_rpmat/common/liveness.py).

With ``--actions sampled`` both evaluations sample the actions instead, in the greedy order
(``RPMATPolicy.set_greedy_when_sampled(("order",))``) and in a sampled one: where greedy actions
score nothing (a GRF policy that keeps the ball without shooting), the order can still be told apart.

    python experiments/order_gap.py logs/mech/order_first_n4_150k_tokens --out results/order_first_n4_150k_tokens
    python experiments/order_gap.py logs/mech/grf_pass_shoot_1000k --actions sampled --episodes 32 --n-envs 4
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from sb3_rpmat.analysis.liveness import read_liveness
from sb3_rpmat.experiment import METRIC_KEYS, evaluate, load_run

TAGS = ("order/entropy_share", "order/first_prob", "roles/info_share", "roles/purity")


def score(result: dict) -> float:
    """The env's success metric where it has one (:data:`~sb3_rpmat.experiment.METRIC_KEYS`), else the mean return."""
    for key in METRIC_KEYS:
        if key in result["metrics"] and len(result["metrics"][key]):
            return float(np.mean(result["metrics"][key]))
    return float(result["returns"].mean())


def gap_row(run_dir: Path, episodes: int, n_envs: int, actions: str = "greedy") -> dict[str, float | str]:
    """One run: its score in the greedy and in a sampled order, with greedy (or sampled) actions."""
    run = load_run(run_dir)
    policy = run.model.policy
    row: dict[str, float | str] = {"run": str(run_dir), "algo": str(run.algo)}
    if not hasattr(policy, "set_sample_when_greedy"):
        raise SystemExit(f"{run_dir}: {run.algo} has no agent order")
    greedy_actions = actions == "greedy"
    scores = []
    for order_sampled in (False, True):
        if greedy_actions:
            policy.set_sample_when_greedy(("order",) if order_sampled else ())
        else:
            policy.set_greedy_when_sampled(() if order_sampled else ("order",))
        result = evaluate(run.model, run.make_env(n_envs=n_envs, seed=10_000), n_episodes=episodes,
                          deterministic=greedy_actions)
        scores.append(score(result))
    row["greedy"], row["sampled_order"] = scores
    row["gap"] = float(row["greedy"]) - float(row["sampled_order"])
    logged = read_liveness(run_dir)
    for tag in TAGS:
        values = logged.get(tag)
        row[tag] = float(values[-1, 1]) if values is not None and len(values) else float("nan")
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("roots", type=Path, nargs="+", help="folders searched for run folders (config.yml)")
    parser.add_argument("--out", type=Path, default=None, help="where to write order_gap.md / .csv")
    parser.add_argument("--episodes", type=int, default=64, help="evaluation episodes per run and mode")
    parser.add_argument("--n-envs", type=int, default=8, help="parallel evaluation envs")
    parser.add_argument("--actions", choices=("greedy", "sampled"), default="greedy",
                        help="the actions of both evaluations: greedy (the paper's evaluation) or sampled")
    args = parser.parse_args()
    runs = sorted({p.parent for root in args.roots for p in root.glob("**/config.yml")})
    rows = [gap_row(run, args.episodes, args.n_envs, args.actions) for run in runs]
    if not rows:
        raise SystemExit(f"no run folders under {', '.join(map(str, args.roots))}")
    header = ["algo", "run", "greedy", "sampled_order", "gap", *TAGS]
    lines = [f"{args.actions.capitalize()} actions, greedy against sampled order: {args.episodes} episodes per run "
             "and mode, "
             "evaluation env seed 10000; diagnostics: the last training rollout's.", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        cells = [f"{row[k]:.3f}" if isinstance(row[k], float) else str(row[k]) for k in header]
        lines.append("| " + " | ".join(cells) + " |")
    text = "\n".join(lines)
    print(text)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "order_gap.md").write_text(text + "\n")
        with open(args.out / "order_gap.csv", "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=header, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
        print(f"wrote {args.out / 'order_gap.md'} and order_gap.csv")


if __name__ == "__main__":
    main()
