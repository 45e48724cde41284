"""Train one preset on the order game and report reward per step and the leader-first rate.

    python experiments/order_game.py --algo rpmat --reveal first --n-agents 2 --steps 200000 --seed 0
"""

from __future__ import annotations

import argparse
import json
import time

import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv

import envs
from envs.order_game import expected_rewards
from sb3_rpmat import make_model
from sb3_rpmat.analysis.orders import collect_order_stats
from sb3_rpmat.experiment import evaluate


def evaluate_order_game(model, env_kwargs: dict, episodes: int = 100, seed: int = 123) -> dict[str, float]:
    """Greedy play: mean reward per step and how often the leader acts first (learned orders)."""
    venv = DummyVecEnv([lambda: envs.make_env("order_game", **env_kwargs)] * 4)
    venv.seed(seed)
    result = evaluate(model, venv, n_episodes=episodes)
    leader_first = float("nan")
    if hasattr(model.policy, "act"):
        leader_first = collect_order_stats(model, venv, episodes).leader_first_rate
    return {"reward": float(result["returns"].mean() / result["lengths"].mean()), "leader_first": leader_first}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--algo", default="rpmat")
    p.add_argument("--reveal", default="first")
    p.add_argument("--n-agents", type=int, default=2)
    p.add_argument("--n-symbols", type=int, default=4)
    p.add_argument("--episode-length", type=int, default=4)
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-envs", type=int, default=16)
    p.add_argument("--n-steps", type=int, default=32)
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--n-epochs", type=int, default=10)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--gamma", type=float, default=0.0)
    p.add_argument("--ent-coef", type=float, default=0.01)
    p.add_argument("--rank-coef", type=float, default=1.0)
    p.add_argument("--score-scale", type=float, default=1.0)
    p.add_argument("--order-ent-coef", type=float, default=0.0)
    p.add_argument("--no-adv-norm", action="store_true")
    p.add_argument("--value-norm", action="store_true")
    p.add_argument("--clip", type=float, default=0.2)
    p.add_argument("--eval-every", type=int, default=0)
    p.add_argument("--out", default="")
    args = p.parse_args()
    th.set_num_threads(1)
    env_kwargs = dict(n_agents=args.n_agents, n_symbols=args.n_symbols, episode_length=args.episode_length,
                      reveal=args.reveal)
    venv = DummyVecEnv([lambda: envs.make_env("order_game", **env_kwargs)] * args.n_envs)
    extra = {}
    policy_kwargs = {}
    if args.algo not in ("mappo", "ippo"):
        extra = dict(rank_coef=args.rank_coef, order_ent_coef=args.order_ent_coef, normalize_values=args.value_norm)
        policy_kwargs = dict(score_scale=args.score_scale, history_len=args.episode_length)
    model = make_model(args.algo, venv, policy_kwargs=policy_kwargs, seed=args.seed, n_steps=args.n_steps,
                       batch_size=args.batch_size, n_epochs=args.n_epochs, learning_rate=args.lr,
                       gamma=args.gamma, ent_coef=args.ent_coef, normalize_advantage=not args.no_adv_norm,
                       clip_range=args.clip, **extra)
    t0 = time.time()
    curve = []
    chunk = args.eval_every or args.steps
    done_steps = 0
    while done_steps < args.steps:
        model.learn(chunk, reset_num_timesteps=False)
        done_steps = model.num_timesteps
        res = evaluate_order_game(model, env_kwargs, episodes=50)
        curve.append({"steps": done_steps, **res})
        print(json.dumps(curve[-1]), flush=True)
    result = {"args": vars(args), "expected": expected_rewards(args.n_agents, args.n_symbols),
              "final": curve[-1], "curve": curve, "seconds": time.time() - t0}
    print(json.dumps({k: result[k] for k in ("final", "expected", "seconds")}))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
