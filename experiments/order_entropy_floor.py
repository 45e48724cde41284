"""The lowest order entropy each score form can reach: a share of log n! that no training can go below.

For each form of the priority scores (sb3_rpmat/nn/rgca.py) the Plackett-Luce logits lie in a
box: ``"paper"`` at ``score_scale`` c gives logits ``c * sigmoid(x)`` in ``(0, c)``; ``"pmat"``
gives ``c * log S`` with ``S`` in ``[1, 10]``, so ``(0, c log 10)``; ``"logit"`` is unbounded.
This script minimises the exact entropy over the box (sb3_rpmat.plackett_luce.min_entropy_share)
and prints the floor per form and number of agents, as a markdown table.

    python experiments/order_entropy_floor.py            # n = 3..8
    python experiments/order_entropy_floor.py --n 8
"""

from __future__ import annotations

import argparse
import math

import torch as th

from sb3_rpmat.plackett_luce import min_entropy_share

FORMS = {  # name -> (low, high) of the logits
    "paper, score_scale 1 (Eq 10-11)": (0.0, 1.0),
    "pmat, score_scale 1 (PMAT's code)": (0.0, math.log(10.0)),
    "paper, score_scale 5": (0.0, 5.0),
    "logit (unbounded)": (0.0, float("inf")),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="+", default=[3, 4, 5, 6, 8], help="numbers of agents")
    parser.add_argument("--restarts", type=int, default=8, help="random starts of the minimisation")
    parser.add_argument("--steps", type=int, default=300, help="Adam steps per start")
    args = parser.parse_args()
    th.set_num_threads(1)
    print("| score form | " + " | ".join(f"n = {n}" for n in args.n) + " |")
    print("|---|" + "---|" * len(args.n))
    for name, (low, high) in FORMS.items():
        shares = [min_entropy_share(n, low, high, restarts=args.restarts, steps=args.steps) for n in args.n]
        print(f"| {name} | " + " | ".join(f"{share:.2f}" for share in shares) + " |")


if __name__ == "__main__":
    main()
