"""Steps per second of a raw PettingZoo env and of the same env behind :class:`envs.JointEnv`.

Both envs are built by the registry from the same factory and seed and are driven by the
same pre-drawn random actions, so they follow the same trajectory (the script checks the
rewards agree). The two are stepped in interleaved chunks to share the machine's noise, and
resets are timed in both. The raw loop builds the per-agent action dict of the live agents,
the least a user of the raw env does. For MaMuJoCo the raw env is gymnasium-robotics'
own ``MultiAgentMujocoEnv`` (the registry's subclass only differs in a cheaper ``state()``).

    python benchmarks/env_throughput.py --env ant8x1 --steps 5000

Prints the table and writes ``benchmarks/results/env_throughput.json`` (one entry per env).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import envs  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "env_throughput.json"


@dataclass
class Args:
    env: str = "ant8x1"  # registered env name (see envs.list_envs())
    steps: int = 5000  # steps timed for each of the two envs
    chunks: int = 20  # interleaved chunks the steps are split into
    seed: int = 0  # seed of the envs and of the random actions
    out: str = str(RESULTS)  # JSON file to update ("" to skip writing)


def raw_env(name: str) -> Any:
    """The baseline: the registry's parallel env, with MaMuJoCo as gymnasium-robotics ships it."""
    entry = envs.get_entry(name)
    if entry.factory == "envs.mamujoco:make_mamujoco":
        from envs.mamujoco import make_mamujoco

        return make_mamujoco(**entry.kwargs, keep_state=False)
    return envs.make_env(name).par_env


def random_actions(joint: envs.JointEnv, steps: int, seed: int) -> np.ndarray:
    """Joint actions for ``steps`` steps, each agent's part within its own action space."""
    rng = np.random.default_rng(seed)
    n, a = joint.n_agents, joint.n_actions
    if joint.discrete:
        dims = np.asarray(joint.act_dims)
        return (rng.random((steps, n)) * dims).astype(np.int64)
    low, high = joint.action_space.low, joint.action_space.high
    return rng.uniform(low, high, size=(steps, n, a)).astype(np.float32)


def raw_runner(par: Any, joint: envs.JointEnv, actions: np.ndarray, seed: int):
    """A function ``run(start, stop) -> (seconds, rewards)`` stepping the raw parallel env."""
    agents, dims = joint.agents, joint.act_dims
    starts = getattr(joint, "_act_starts", [0] * len(agents))
    slices = [(a, i, d, s) for i, (a, d, s) in enumerate(zip(agents, dims, starts))]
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
            rewards.append(float(next(iter(rew.values()))) if rew else 0.0)
            if not par.agents:
                par.reset()
        return time.perf_counter() - t0, rewards

    return run


def joint_runner(joint: envs.JointEnv, actions: np.ndarray, seed: int):
    """A function ``run(start, stop) -> (seconds, rewards)`` stepping the JointEnv."""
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
    """Time ``steps`` raw and ``steps`` joint steps of ``env`` in interleaved chunks."""
    joint = envs.make_env(env)
    par = raw_env(env)
    actions = random_actions(joint, steps, seed)
    run_raw = raw_runner(par, joint, actions, seed)
    run_joint = joint_runner(joint, actions, seed)
    bounds = np.linspace(0, steps, chunks + 1).astype(int)
    t_raw, t_joint = np.zeros(chunks), np.zeros(chunks)
    r_raw: list[float] = []
    r_joint: list[float] = []
    for c in range(chunks):
        lo, hi = int(bounds[c]), int(bounds[c + 1])
        first_raw = c % 2 == 0
        for is_raw in (first_raw, not first_raw):
            if is_raw:
                t_raw[c], rew = run_raw(lo, hi)
                r_raw += rew
            else:
                t_joint[c], rew = run_joint(lo, hi)
                r_joint += rew
    same = bool(np.allclose(r_raw, r_joint))
    joint.close()
    par.close()
    return {
        "env": env,
        "steps": steps,
        "chunks": chunks,
        "raw_steps_per_s": steps / t_raw.sum(),
        "joint_steps_per_s": steps / t_joint.sum(),
        # joint rate / raw rate over all steps, and the median over chunks (robust to load bursts)
        "ratio": float(t_raw.sum() / t_joint.sum()),
        "ratio_median_chunk": float(np.median(t_raw / t_joint)),
        "same_rewards": same,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def main(args: Args) -> dict[str, Any]:
    res = measure(args.env, args.steps, args.chunks, args.seed)
    print(f"{'env':<16}{'raw steps/s':>14}{'joint steps/s':>16}{'ratio':>8}{'median':>8}  same rewards")
    print(
        f"{res['env']:<16}{res['raw_steps_per_s']:>14,.0f}{res['joint_steps_per_s']:>16,.0f}"
        f"{res['ratio']:>8.3f}{res['ratio_median_chunk']:>8.3f}  {res['same_rewards']}"
    )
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
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default=defaults.env, help="registered env name (envs.list_envs())")
    p.add_argument("--steps", type=int, default=defaults.steps, help="steps timed per env")
    p.add_argument("--chunks", type=int, default=defaults.chunks, help="interleaved chunks")
    p.add_argument("--seed", type=int, default=defaults.seed, help="seed of envs and actions")
    p.add_argument("--out", default=defaults.out, help="JSON file to update ('' to skip)")
    return Args(**vars(p.parse_args(argv)))


if __name__ == "__main__":
    main(parse_args())
