"""The official MAT model beside ours: one training minibatch and action generation, interleaved.

    python benchmarks/official_mat.py --official-mat PATH   # PATH: a checkout of PKU-MARL/Multi-Agent-Transformer

The checkout is no dependency and none of its code is in this project: the script imports the
checkout's ``mat.algorithms`` and ``mat.config`` from PATH at run time. (A stub package stands in
for the checkout's ``mat/__init__.py``, which imports all its environments; only the model,
policy and trainer modules are loaded, with torch and numpy.) Its ``TransformerPolicy`` and
``MATTrainer`` get its own config parser's defaults with its MA-MuJoCo settings on top (lr 5e-5,
10 epochs, clip 0.05, entropy 0.001, max grad norm 0.5, n_block 1, n_embd 64, n_head 1), and
the shapes of ant8x1 (n = 8 agents, obs 40, state 105, one action dimension).

* **training minibatch** of ``--minibatch`` joint steps (MAT's MA-MuJoCo minibatch: 40 envs x
  100 steps in 40 minibatches = 100): the official ``MATTrainer.ppo_update`` on a batch laid out
  as its buffer's generator yields it (forward, its losses, backward, grad clip, Adam) vs ours
  (``training.minibatch_update``: ``compute_losses``, backward, clip, Adam) on an ant8x1 rollout;
* **action generation** for ``--envs`` envs: the official ``TransformerPolicy.get_actions``
  (numpy in, as its runner calls it, under ``no_grad``) vs our ``RPMATPolicy.act`` inside
  ``fixed_weights()`` as a rollout calls it (the MAT and RPMAT presets; ``mat recompute`` =
  our MAT preset decoding MAT's way, :mod:`sb3_rpmat.nn.recompute`).

Each group's variants take turns in interleaved rounds in this one process; ``ratio`` = time /
the official MAT's. The official model is also timed under ``native_kernels()`` (oneDNN off, what
our ``act`` and ``RPMAT.train`` use) to separate the kernel choice from the code.

Writes ``benchmarks/results/official_mat.json`` (``--clock cpu``: ``official_mat_cpu.json``).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import subprocess
import sys
import types
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from common import CLOCKS, interleaved, median_ratio, parser, print_table, setup, synchronize, write_json
from generation import OBS_DIM, STATE_DIM, act_fn, build, full_history, observations
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv
from training import minibatch_update

import envs
from sb3_rpmat import make_model
from sb3_rpmat.common.kernels import native_kernels

#: the official MA-MuJoCo settings (docs/references.md) over its config parser's defaults
MUJOCO = dict(algorithm_name="mat", env_name="mujoco", lr=5e-5, ppo_epoch=10, clip_param=0.05, num_mini_batch=40,
              entropy_coef=0.001, max_grad_norm=0.5, n_block=1, n_embd=64, n_head=1)
ANT_AGENTS = 8


def import_official(path: Path) -> types.SimpleNamespace:
    """The official policy, trainer and config modules, imported from the checkout at ``path``."""
    root = path / "mat"
    needed = ["algorithms/mat/algorithm/transformer_policy.py", "algorithms/mat/mat_trainer.py", "config.py"]
    missing = [f for f in needed if not (root / f).is_file()]
    if missing:
        raise SystemExit(f"--official-mat {path}: not a MAT checkout (missing mat/{', mat/'.join(missing)})")
    package = types.ModuleType("mat")  # instead of the checkout's mat/__init__.py (it imports every env)
    package.__path__ = [str(root)]
    sys.modules["mat"] = package
    return types.SimpleNamespace(
        policy=importlib.import_module("mat.algorithms.mat.algorithm.transformer_policy").TransformerPolicy,
        trainer=importlib.import_module("mat.algorithms.mat.mat_trainer").MATTrainer,
        config=importlib.import_module("mat.config").get_config,
    )


def checkout_commit(path: Path) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.strip()


def official_policy(mat: types.SimpleNamespace, n: int, device: th.device, seed: int):
    args = mat.config().parse_known_args([])[0]
    for key, value in MUJOCO.items():
        setattr(args, key, value)
    inf = np.float32(np.inf)
    obs_space = spaces.Box(-inf, inf, (OBS_DIM,), np.float32)
    state_space = spaces.Box(-inf, inf, (STATE_DIM,), np.float32)
    act_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    th.manual_seed(seed)
    with contextlib.redirect_stdout(io.StringIO()):  # it prints its spaces
        policy = mat.policy(args, obs_space, state_space, act_space, n, device=device)
    return policy, mat.trainer(args, policy, n, device=device), args


def official_sample(policy, n: int, steps: int, seed: int) -> tuple:
    """A minibatch as the official buffer's generator yields it: ``steps * n`` rows per field."""
    rng = np.random.default_rng(seed)
    rows = steps * n
    obs = rng.standard_normal((rows, OBS_DIM)).astype(np.float32)
    state = rng.standard_normal((rows, STATE_DIM)).astype(np.float32)
    actions = rng.uniform(-1, 1, (rows, 1)).astype(np.float32)
    rnn = np.zeros((rows, 1, 64), np.float32)
    ones = np.ones((rows, 1), np.float32)
    with th.no_grad():  # old log-probs and values of the same weights: ratios start at 1
        values, log_probs, _ = policy.evaluate_actions(state, obs, rnn, rnn, actions, ones, None, ones)
    returns = values.numpy() + rng.standard_normal((rows, 1)).astype(np.float32)
    advantages = rng.standard_normal((rows, 1)).astype(np.float32)
    return (state, obs, rnn, rnn, actions, values.numpy(), returns, ones, ones, log_probs.numpy(), advantages, None)


def training_group(mat, args: argparse.Namespace, device: th.device) -> dict[str, Any]:
    """One minibatch update of each model; ours train on an ant8x1 rollout, hence ANT_AGENTS agents."""
    policy, trainer, _ = official_policy(mat, ANT_AGENTS, device, args.seed)
    sample = official_sample(policy, ANT_AGENTS, args.minibatch, args.seed)
    trainer.prep_training()

    def official(kernels=contextlib.nullcontext):
        def run() -> None:
            with kernels():
                trainer.ppo_update(sample)
            synchronize(device)
        return run

    variants = {"official MAT": official(), "official MAT, oneDNN off": official(native_kernels)}
    for algo in ("mat", "rpmat"):
        venv = DummyVecEnv([lambda: envs.make_env("ant8x1")] * args.minibatch_envs)
        model = make_model(algo, venv, seed=args.seed, device=device, n_steps=args.minibatch,
                           batch_size=args.minibatch, n_epochs=1)
        model.learn(args.minibatch * args.minibatch_envs)  # one rollout (and an untimed update) to draw from
        variants[f"ours: {algo}"] = minibatch_update(model)["forward+backward+step"]
    return variants


def acting_group(mat, args: argparse.Namespace, device: th.device, stack: contextlib.ExitStack) -> dict[str, Any]:
    """One action-generation call of each model (ours on synthetic observations, any ``--agents``)."""
    n, batch = args.agents, args.envs
    policy, trainer, _ = official_policy(mat, n, device, args.seed)
    trainer.prep_rollout()
    obs_t = observations(n, batch, device)
    obs = obs_t["obs"].cpu().numpy().reshape(batch * n, OBS_DIM)
    state = np.repeat(obs_t["state"].cpu().numpy(), n, axis=0)
    rnn = np.zeros((batch * n, 1, 64), np.float32)
    masks = np.ones((batch * n, 1), np.float32)

    def official(kernels=contextlib.nullcontext):
        def run() -> None:
            with th.no_grad(), kernels():
                policy.get_actions(state, obs, rnn, rnn, masks)
            synchronize(device)
        return run

    variants = {"official MAT": official(), "official MAT, oneDNN off": official(native_kernels)}
    for algo, mode in (("mat", "cache"), ("mat", "recompute"), ("rpmat", "cache")):
        ours = build(algo, n, device, args.seed)
        memory = full_history(ours, obs_t)
        stack.enter_context(ours.decoder.fixed_weights())  # as in a rollout: the cache folds the weights once
        variants[f"ours: {algo}" + (" recompute" if mode == "recompute" else "")] = act_fn(
            ours, mode, obs_t, memory, device)
    return variants


def table(times: dict[str, np.ndarray], unit: int, what: str) -> list[dict[str, Any]]:
    base = times["official MAT"]
    return [{"algorithm": name, "batch": unit, "ms/call": float(np.median(t)) * 1e3,
             "env-steps/s": unit / float(np.median(t)), "ratio": median_ratio(t, base), "what": what}
            for name, t in times.items()]


def main(args: argparse.Namespace) -> dict[str, Any]:
    device = setup(args)
    rounds = 3 if args.quick else args.rounds
    path = Path(args.official_mat).expanduser().resolve()
    mat = import_official(path)
    training = training_group(mat, args, device)
    train_times = interleaved(training, rounds, calls=2, clock=CLOCKS[args.clock])
    with contextlib.ExitStack() as stack:
        act_times = interleaved(acting_group(mat, args, device, stack), rounds, calls=4, clock=CLOCKS[args.clock])
    train_rows = table(train_times, args.minibatch, f"training minibatch of {args.minibatch} joint steps")
    act_rows = table(act_times, args.envs, f"action generation, {args.envs} envs")
    for row in train_rows:
        row["n_agents"] = ANT_AGENTS
    for row in act_rows:
        row["n_agents"] = args.agents
    print(f"official MAT ({path}) vs ours, {device}, {th.get_num_threads()} thread(s), {args.clock} clock, "
          f"median of {rounds} interleaved rounds; ratio = time / official MAT's")
    print(f"training: one minibatch of {args.minibatch} joint steps x {ANT_AGENTS} agents (forward, loss, backward, "
          "clip, Adam); env-steps/s = joint steps per second of update")
    print_table(train_rows)
    print(f"acting: one call for {args.envs} envs x {args.agents} agents")
    print_table(act_rows)
    payload = {"args": vars(args), "official_commit": checkout_commit(path), "official_settings": MUJOCO,
               "training_rows": train_rows, "acting_rows": act_rows,
               "seconds": {"training": {k: v.tolist() for k, v in train_times.items()},
                           "acting": {k: v.tolist() for k, v in act_times.items()}}}
    write_json("official_mat" if args.clock == "wall" else f"official_mat_{args.clock}", args, payload)
    return payload


if __name__ == "__main__":
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--official-mat", required=True, metavar="PATH",
                   help="checkout of github.com/PKU-MARL/Multi-Agent-Transformer (imported from there at run time)")
    p.add_argument("--agents", type=int, default=8, help="agents in the acting group (training: ant8x1's 8)")
    p.add_argument("--minibatch", type=int, default=100, help="joint steps per training minibatch (MAT's MuJoCo: 100)")
    p.add_argument("--minibatch-envs", type=int, default=8, help="envs of the rollout our minibatches are drawn from")
    p.add_argument("--envs", type=int, default=8, help="envs per action-generation call")
    p.add_argument("--rounds", type=int, default=11, help="interleaved rounds (medians over them)")
    p.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                   help="wall time, or cpu: this thread's CPU time, which other users' load hardly moves")
    p.add_argument("--seed", type=int, default=0, help="seed of the models and data")
    main(p.parse_args())
