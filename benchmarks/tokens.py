"""What tokens that say who acted cost: acting time and the operators of one training minibatch.

Each preset is built twice with the same weights' shapes but two token forms: MAT's action-only
token (``tokens="action"``) and the preset's own (rpmat: ``"agent_role"``, the acting agent's
``o_hat`` and role vector; mat_random and pmat: ``"agent"``). Acting: ``RPMATPolicy.act`` (with
``advance_memory``, a rollout step) on synthetic ant8x1-sized observations, the two forms taking
turns in interleaved rounds, inside ``decoder.fixed_weights()`` as a rollout calls it. Training:
the operators one rpmat minibatch update dispatches (forward, backward, clip + Adam), counted on
a real order-game rollout as ``benchmarks/training.py`` counts them.

    python benchmarks/tokens.py            # n = 8, 32; batch 8 and 40; ~1 min
    python benchmarks/tokens.py --quick

Writes ``benchmarks/results/tokens.json``. Targets it prints against: acting with the preset's
tokens <= 1.1x acting with action-only tokens (rpmat, n = 8, batch 8); operators per rpmat
minibatch <= 1,500.
"""

from __future__ import annotations

import argparse
import contextlib
from typing import Any

import numpy as np
from common import check, interleaved, median_ratio, parser, setup, write_json
from generation import build, full_history, observations, step_fn
from stable_baselines3.common.vec_env import DummyVecEnv
from training import minibatch_ops

import envs
from sb3_rpmat import make_model

OWN_TOKENS = {"rpmat": "agent_role", "mat_random": "agent", "pmat": "agent"}


def operators(tokens: str) -> dict[str, int]:
    venv = DummyVecEnv([lambda: envs.make_env("order_game", n_agents=4, reveal="first")] * 4)
    model = make_model("rpmat", venv, env_name="order_game", seed=0, n_steps=25, batch_size=100,
                       policy_kwargs=dict(tokens=tokens))
    model.learn(100)
    return minibatch_ops(model)


def main(args: argparse.Namespace) -> dict[str, Any]:
    device = setup(args)
    rounds = 5 if args.quick else args.rounds
    rows, ratios = [], {}
    for algo in args.algos:
        for n in args.agents:
            for batch in args.batches:
                obs = observations(n, batch, device)
                policies = {tokens: build(f"{algo}:tokens={tokens}", n, device)
                            for tokens in ("action", OWN_TOKENS[algo])}
                variants = {tokens: step_fn(policy, "cache", obs, full_history(policy, obs), device)
                            for tokens, policy in policies.items()}
                with contextlib.ExitStack() as stack:  # as in a rollout: each policy folds its weights once
                    for policy in policies.values():
                        stack.enter_context(policy.decoder.fixed_weights())
                    times = interleaved(variants, rounds, calls=5)
                ratio = median_ratio(times[OWN_TOKENS[algo]], times["action"])
                ratios[f"{algo}/n={n}/batch={batch}"] = ratio
                rows.append({"algorithm": algo, "tokens": OWN_TOKENS[algo], "n_agents": n, "batch": batch,
                             "action ms": float(np.median(times["action"])) * 1e3,
                             "own ms": float(np.median(times[OWN_TOKENS[algo]])) * 1e3,
                             "own / action": ratio})
    print(f"{'algorithm':<11} {'tokens':<11} {'n':>3} {'batch':>5} {'action ms':>10} {'own ms':>8} "
          f"{'own / action':>12}")
    for row in rows:
        print(f"{row['algorithm']:<11} {row['tokens']:<11} {row['n_agents']:>3} {row['batch']:>5} "
              f"{row['action ms']:>10.3f} {row['own ms']:>8.3f} {row['own / action']:>12.3f}")
    ops = {tokens: operators(tokens) for tokens in ("action", "agent_role")}
    for tokens, counts in ops.items():
        print(f"rpmat minibatch operators, tokens={tokens}: {sum(counts.values())} ({counts})")
    targets = []
    if "rpmat/n=8/batch=8" in ratios:
        targets.append(check("rpmat acting, own tokens / action tokens, n=8, batch 8",
                             ratios["rpmat/n=8/batch=8"], 1.1))
    targets.append(check("rpmat minibatch operators (agent_role tokens)", sum(ops["agent_role"].values()), 1500))
    payload = {"acting": rows, "ratios": ratios, "minibatch_operators": ops, "targets": targets}
    write_json("tokens", args, payload)
    return payload


if __name__ == "__main__":
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--algos", nargs="+", default=["rpmat", "mat_random"], help="presets whose order is not fixed")
    p.add_argument("--agents", nargs="+", type=int, default=[8, 32], help="numbers of agents")
    p.add_argument("--batches", nargs="+", type=int, default=[8, 40], help="batch sizes (envs per call)")
    p.add_argument("--rounds", type=int, default=21, help="interleaved rounds (medians over them)")
    main(p.parse_args())
