"""Rollout buffer memory: bytes per stored env step, RPMAT vs MAPPO, and no per-step Python objects.

Both algorithms collect one rollout on ant8x1 (``DummyVecEnv``); the buffer's numpy arrays are
then summed field by field (``RPMATRolloutBuffer`` vs SB3's ``DictRolloutBuffer`` under plain PPO
+ MAPPOPolicy). "During update" is the same after ``get()`` has flattened the arrays (RPMAT then
also holds the window memory's source: the prefix plus the stored observations).

Per-step objects: the Python objects reachable from the buffer (a numpy array counts as one)
are counted after rollouts of ``n_steps`` and ``2 * n_steps`` steps; a buffer that keeps
anything per step has more objects in the second. The Python heap growth over repeated
rollouts is also reported (``tracemalloc``; numpy data is preallocated, so it should be ~0).

    python benchmarks/memory.py

Writes ``benchmarks/results/memory.json``.
"""

from __future__ import annotations

import argparse
import gc
import tracemalloc
from typing import Any

import numpy as np
import torch as th
from common import parser, print_table, setup, write_json
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv

import envs
from sb3_rpmat import make_model

LEAVES = (np.ndarray, th.Tensor, spaces.Space, th.device, str, bytes, int, float, bool, type(None))


def arrays(buffer: Any) -> dict[str, np.ndarray]:
    """Every numpy array the buffer holds, by field name (observation keys as ``obs/<key>``; RPMAT's
    buffer lists its own, the role memory's store included)."""
    if hasattr(buffer, "arrays"):
        return dict(buffer.arrays())
    out = {name: v for name, v in vars(buffer).items() if isinstance(v, np.ndarray)}
    out.update({f"obs/{k}": v for k, v in buffer.observations.items()})
    return out


def reachable_objects(buffer: Any) -> int:
    """Python objects reachable from the buffer's attributes; arrays, tensors and spaces count once."""
    seen: set[int] = set()
    stack = list(vars(buffer).values())
    while stack:
        obj = stack.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        if not isinstance(obj, LEAVES):
            stack.extend(gc.get_referents(obj))
    return len(seen)


def collect(algo: str, n_envs: int, n_steps: int, seed: int, device: th.device):
    venv = DummyVecEnv([lambda: envs.make_env("ant8x1")] * n_envs)
    model = make_model(algo, venv, seed=seed, device=device, n_steps=n_steps, batch_size=n_steps * n_envs)
    _, callback = model._setup_learn(10**9, callback=None)

    def rollout() -> None:
        model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=n_steps)

    rollout()
    return model, rollout


def measure(algo: str, args: argparse.Namespace, device: th.device) -> dict[str, Any]:
    model, rollout = collect(algo, args.n_envs, args.n_steps, args.seed, device)
    buffer = model.rollout_buffer
    steps = buffer.buffer_size * buffer.n_envs
    fields = {k: {"shape": list(v.shape), "dtype": str(v.dtype), "bytes_per_step": v.nbytes / steps}
              for k, v in arrays(buffer).items()}
    stored = sum(f["bytes_per_step"] for f in fields.values())
    objects_short = reachable_objects(buffer)
    tracemalloc.start()
    rollout()
    before = tracemalloc.get_traced_memory()[0]
    for _ in range(args.repeat):
        rollout()
    growth = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    next(buffer.get(args.n_steps))  # flattens in place (RPMAT's window memory: builds the window source)
    during = sum(v.nbytes for v in arrays(buffer).values()) / steps
    long_model, _ = collect(algo, args.n_envs, 2 * args.n_steps, args.seed, device)
    objects_long = reachable_objects(long_model.rollout_buffer)
    own = getattr(buffer, "nbytes_per_step", None)
    return {
        "buffer": type(buffer).__name__, "bytes_per_step": stored, "bytes_per_step_during_update": during,
        "nbytes_per_step_method": own() if own is not None else None, "fields": fields,
        "objects": {f"n_steps={args.n_steps}": objects_short, f"n_steps={2 * args.n_steps}": objects_long},
        "per_step_objects": (objects_long - objects_short) / args.n_steps,
        "python_heap_growth_bytes_per_rollout": growth / args.repeat,
        "n_agents": getattr(model.policy, "n_agents", None),
    }


def main(args: argparse.Namespace) -> dict[str, Any]:
    device = setup(args)
    if args.quick:
        args.n_steps, args.repeat = 16, 1
    results = {algo: measure(algo, args, device) for algo in args.algos}
    base = results[args.algos[-1]]["bytes_per_step"]
    rows = [{
        "algorithm": f"{algo} ({r['buffer']})", "n_agents": r["n_agents"], "batch": args.n_envs,
        "ratio": r["bytes_per_step"] / base, "bytes/step": r["bytes_per_step"],
        "bytes/step in update": r["bytes_per_step_during_update"], "objects/step": r["per_step_objects"],
        "heap growth B/rollout": r["python_heap_growth_bytes_per_rollout"],
    } for algo, r in results.items()]
    print(f"rollout buffers after {args.n_steps} steps x {args.n_envs} envs (ant8x1); ratio = bytes/step over "
          f"{args.algos[-1]}'s; objects/step = growth of reachable Python objects per extra stored step")
    print_table(rows, extra=("bytes/step", "bytes/step in update", "objects/step", "heap growth B/rollout"))
    for algo, r in results.items():
        print(f"  {algo}: " + ", ".join(f"{k} {f['bytes_per_step']:.0f}" for k, f in r["fields"].items()
                                         if f["bytes_per_step"] >= 1))
    payload = {"args": vars(args), "rows": rows, "buffers": results}
    write_json("memory", args, payload)
    return payload


if __name__ == "__main__":
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--algos", nargs="+", default=["rpmat_window", "rpmat", "mat", "mappo"],
                   help="presets; ratios against the last")
    p.add_argument("--n-envs", type=int, default=8, help="DummyVecEnv size")
    p.add_argument("--n-steps", type=int, default=100, help="rollout steps per env")
    p.add_argument("--repeat", type=int, default=3, help="rollouts over which the Python heap growth is measured")
    p.add_argument("--seed", type=int, default=0, help="seed")
    main(p.parse_args())
