"""Steps per second of a raw PettingZoo env and of the same env behind :class:`envs.JointEnv`.

All envs are built from the same registry entry and seed and driven by the same pre-drawn
random actions, so they follow the same trajectory (the script checks that the rewards
agree). They are stepped in interleaved chunks, in rotating order, so they share the
machine's load; resets are timed too. A raw loop builds the per-agent action dict of the live
agents, the least a user of the raw env does.

Rows:

* ``raw``: the PettingZoo env as its package ships it (for MaMuJoCo gymnasium-robotics' own
  ``MultiAgentMujocoEnv``);
* ``registry raw`` (MaMuJoCo only): the parallel env the registry builds, which reuses the
  single-agent observation for ``state()`` and the agents' observations;
* ``joint``: ``envs.make_env(name)``, i.e. ``JointEnv`` around the registry's env.

``ratio`` is joint / raw steps per second; ``wrapper_ratio`` is joint / registry raw (the
``JointEnv`` overhead alone).

    python benchmarks/env_throughput.py --env ant8x1 --steps 5000

Prints the table and writes ``benchmarks/results/env_throughput.json`` (one entry per env).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import envs  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "env_throughput.json"
Runner = Callable[[int, int], tuple[float, list[float]]]


@dataclass
class Args:
    env: str = "ant8x1"  # registered env name (see envs.list_envs())
    steps: int = 5000  # steps timed for each env
    chunks: int = 20  # interleaved chunks the steps are split into
    seed: int = 0  # seed of the envs and of the random actions
    out: str = str(RESULTS)  # JSON file to update ("" to skip writing)


def upstream_env(name: str) -> Any | None:
    """The env as its package ships it, where the registry's differs (MaMuJoCo), else None."""
    entry = envs.get_entry(name)
    if entry.factory == "envs.mamujoco:make_mamujoco":
        from envs.mamujoco import make_mamujoco

        return make_mamujoco(**entry.kwargs, fast=False)
    return None


def random_actions(joint: envs.JointEnv, steps: int, seed: int) -> np.ndarray:
    """Joint actions for ``steps`` steps, each agent's part within its own action space."""
    rng = np.random.default_rng(seed)
    n, a = joint.n_agents, joint.n_actions
    if joint.discrete:
        dims = np.asarray(joint.act_dims)
        return (rng.random((steps, n)) * dims).astype(np.int64)
    low, high = joint.action_space.low, joint.action_space.high
    return rng.uniform(low, high, size=(steps, n, a)).astype(np.float32)


def raw_runner(par: Any, joint: envs.JointEnv, actions: np.ndarray, seed: int) -> Runner:
    """``run(start, stop) -> (seconds, team rewards)`` stepping a raw parallel env."""
    starts = getattr(joint, "_act_starts", [0] * joint.n_agents)
    slices = [(a, i, d, s) for i, (a, d, s) in enumerate(zip(joint.agents, joint.act_dims, starts))]
    discrete = joint.discrete
    par.reset(seed=seed)

    def run(start: int, stop: int) -> tuple[float, list[float]]:
        rewards = []
        t0 = time.perf_counter()
        for t in range(start, stop):
            live = set(par.agents)
            act = actions[t]
            if discrete:
                d = {a: int(act[i]) + s for a, i, _, s in slices if a in live}
            else:
                d = {a: act[i, :n] for a, i, n, _ in slices if a in live}
            _, rew, _, _, _ = par.step(d)
            rewards.append(float(np.mean([rew[a] for a in d])) if d else 0.0)  # the joint env's "mean"
            if not par.agents:
                par.reset()
        return time.perf_counter() - t0, rewards

    return run


def joint_runner(joint: envs.JointEnv, actions: np.ndarray, seed: int) -> Runner:
    """``run(start, stop) -> (seconds, team rewards)`` stepping the JointEnv."""
    joint.reset(seed=seed)

    def run(start: int, stop: int) -> tuple[float, list[float]]:
        rewards = []
        t0 = time.perf_counter()
        for t in range(start, stop):
            _, r, term, trunc, _ = joint.step(actions[t])
            rewards.append(float(r))
            if term or trunc:
                joint.reset()
        return time.perf_counter() - t0, rewards

    return run


def measure(env: str, steps: int, chunks: int = 20, seed: int = 0) -> dict[str, Any]:
    """Time ``steps`` steps of each row's env for ``env``, in interleaved chunks."""
    joint = envs.make_env(env)
    actions = random_actions(joint, steps, seed)
    upstream = upstream_env(env)
    registry_raw = envs.make_env(env).par_env
    built = {"raw": upstream if upstream is not None else registry_raw}
    if upstream is not None:
        built["registry_raw"] = registry_raw

    def make_runners() -> dict[str, Runner]:
        out = {k: raw_runner(p, joint, actions, seed) for k, p in built.items()}
        out["joint"] = joint_runner(joint, actions, seed)
        return out

    for run in make_runners().values():  # warm-up (JIT-compiled envs such as SMAX), untimed
        run(0, min(2, steps))
    runners = make_runners()  # reset with the seed again: all start the same trajectory
    names = list(runners)
    seconds = {k: np.zeros(chunks) for k in names}
    rewards: dict[str, list[float]] = {k: [] for k in names}
    bounds = np.linspace(0, steps, chunks + 1).astype(int)
    for c in range(chunks):
        for k in names[c % len(names) :] + names[: c % len(names)]:  # rotate who goes first
            seconds[k][c], rew = runners[k](int(bounds[c]), int(bounds[c + 1]))
            rewards[k] += rew
    for p in (*built.values(), joint):
        p.close()
    res: dict[str, Any] = {"env": env, "steps": steps, "chunks": chunks}
    for k in names:
        res[f"{k}_steps_per_s"] = steps / seconds[k].sum()
    # rate ratios over all steps, and the median over chunks (robust to load bursts)
    base = "registry_raw" if upstream is not None else "raw"
    res["ratio"] = float(seconds["raw"].sum() / seconds["joint"].sum())
    res["ratio_median_chunk"] = float(np.median(seconds["raw"] / seconds["joint"]))
    res["wrapper_ratio"] = float(seconds[base].sum() / seconds["joint"].sum())
    res["wrapper_ratio_median_chunk"] = float(np.median(seconds[base] / seconds["joint"]))
    res["same_rewards"] = all(np.allclose(rewards[k], rewards["joint"]) for k in names)
    res.update(python=platform.python_version(), machine=platform.machine(), time=time.strftime("%Y-%m-%d %H:%M:%S"))
    return res


def main(args: Args) -> dict[str, Any]:
    res = measure(args.env, args.steps, args.chunks, args.seed)
    print(f"{args.env}: {args.steps} random-action steps per env, {args.chunks} interleaved chunks")
    print(f"{'':<14}{'steps/s':>10}")
    for k in ("raw", "registry_raw", "joint"):
        if f"{k}_steps_per_s" in res:
            print(f"{k:<14}{res[f'{k}_steps_per_s']:>10,.0f}")
    print(f"joint / raw          {res['ratio']:.3f} (median over chunks {res['ratio_median_chunk']:.3f})")
    print(
        f"joint / registry raw {res['wrapper_ratio']:.3f} (median over chunks "
        f"{res['wrapper_ratio_median_chunk']:.3f})  [JointEnv overhead alone]"
    )
    print(f"same rewards: {res['same_rewards']}")
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        table = json.loads(out.read_text()) if out.exists() else {}
        table[args.env] = res
        out.write_text(json.dumps(table, indent=2) + "\n")
        print(f"wrote {out}")
    return res


def parse_args(argv: list[str] | None = None) -> Args:
    defaults = Args()
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--env", default=defaults.env, help="registered env name (envs.list_envs())")
    p.add_argument("--steps", type=int, default=defaults.steps, help="steps timed per env")
    p.add_argument("--chunks", type=int, default=defaults.chunks, help="interleaved chunks")
    p.add_argument("--seed", type=int, default=defaults.seed, help="seed of envs and actions")
    p.add_argument("--out", default=defaults.out, help="JSON file to update ('' to skip)")
    return Args(**vars(p.parse_args(argv)))


if __name__ == "__main__":
    main(parse_args())
