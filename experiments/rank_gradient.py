"""How strongly each loss term pulls on the shared encoder: gradient norms on one rollout.

RPMAT's rank loss (Eq 13) reaches the shared encoder through the scores (``encoder_rank_grad``,
on by default), beside the PPO policy and value losses. This collects one rollout of a fresh
model with the preset's settings for the env, normalises its advantages as training does, and
prints the L2 norm of each term's gradient (with its loss weight) on the encoder's parameters and
on all parameters, for the rank loss with the raw and the centred team advantage
(``RPMAT(rank_advantage=...)``):

    python experiments/rank_gradient.py --env smax_3s5z_vs_3s6z --algo rpmat --seed 0
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch as th

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sb3_rpmat import experiment, make_model  # noqa: E402


def grad_norm(loss: th.Tensor, model: th.nn.Module, module: th.nn.Module) -> float:
    """L2 norm of ``loss``'s gradient over ``module``'s parameters (``model``'s gradients cleared first)."""
    model.zero_grad()
    loss.backward(retain_graph=True)
    return float(th.sqrt(sum((p.grad**2).sum() for p in module.parameters() if p.grad is not None)))


def main(args: argparse.Namespace) -> dict[str, dict[str, float]]:
    th.set_num_threads(args.threads)
    hp = experiment.load_hyperparams(args.algo, args.env)
    algo_kwargs, policy_kwargs = experiment.model_kwargs(hp)
    venv = experiment.make_env(args.env, hp.get("env_kwargs") or {}, int(hp["n_envs"]), seed=args.seed)
    model = make_model(args.algo, venv, policy_kwargs, seed=args.seed, device="cpu", verbose=0, **algo_kwargs)
    if not model.policy.learns_order:
        raise SystemExit(f"{args.algo} has no learned order, so no rank loss")
    _, callback = model._setup_learn(model.n_steps * model.n_envs)
    callback.on_training_start(locals(), globals())
    assert model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
    buffer = model.rollout_buffer
    buffer.normalize_advantages()
    batch = next(buffer.get(None))
    policy = model.policy
    clip = float(model.clip_range(1.0))
    out: dict[str, dict[str, float]] = {}
    print(f"{args.algo} on {args.env}, seed {args.seed}: one rollout of {buffer.buffer_size} x {buffer.n_envs} steps")
    print(f"{'rank advantage':<16}{'baseline':>10}{'encoder: rank':>15}{'policy':>9}{'value':>9}"
          f"{'all: rank':>11}{'ppo':>8}")
    clip_rank = clip if model.clip_range_rank is None else float(model.clip_range_rank)
    for form in ("raw", "centred"):
        model.rank_advantage = form
        baseline = model.rank_baseline(buffer)
        losses = model.compute_losses(batch, clip, None, clip_rank, rank_baseline=baseline)
        rank = model.rank_coef * losses["rank_loss"]
        value = model.vf_coef * losses["value_loss"]
        row = {
            "baseline": baseline,
            "encoder_rank": grad_norm(rank, policy, policy.encoder),
            "encoder_policy": grad_norm(losses["policy_loss"], policy, policy.encoder),
            "encoder_value": grad_norm(value, policy, policy.encoder),
            "all_rank": grad_norm(rank, policy, policy),
            "all_ppo": grad_norm(losses["policy_loss"] + value, policy, policy),
        }
        out[form] = row
        print(f"{form:<16}{row['baseline']:>10.3f}{row['encoder_rank']:>15.4f}{row['encoder_policy']:>9.4f}"
              f"{row['encoder_value']:>9.4f}{row['all_rank']:>11.4f}{row['all_ppo']:>8.4f}")
    venv.close()
    return out


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--env", default="smax_3s5z_vs_3s6z", help="registered env name")
    p.add_argument("--algo", default="rpmat", help="a preset with a learned order")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    return p.parse_args(argv)


if __name__ == "__main__":
    main(parse_args())
