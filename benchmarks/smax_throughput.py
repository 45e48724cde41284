"""SMAX env-steps per second: :class:`envs.smax_vec.SMAXVecEnv` against the per-env adapter.

One run measures, on one core (the process pins itself to its first allowed core; XLA and torch
use one thread):

1. stepping with random valid actions, for each map and number of envs: the vec env
   (``--vec-env jax``) and the per-env adapter ``Monitor(SuccessInfo(JointEnv(SMAXParallelEnv)))``
   under ``DummyVecEnv`` and under ``sb3_rpmat.BatchedSubprocVecEnv`` (one worker per allowed core,
   so one here). The three take turns in rounds (rotating order) and the rate is the median over
   rounds, so load from other processes hits them alike; only ``step()`` is timed;
2. where a vec env step goes, for each map at ``--breakdown-envs`` envs (MAT's 32 by default):
   jaxmarl's own ``step_env`` and ``reset``, jitted and vmapped over the envs with nothing around
   them, against one whole ``SMAXVecEnv.step`` (the simulation, the resets of finished battles,
   the joint observation, the host copy and the infos), process CPU time, interleaved rounds;
3. ``RPMAT.learn`` for ``--learn-rollouts`` rollouts of MAT's SMAC layout (32 envs x 100 steps,
   the ``rpmat`` preset's smax section) on ``--learn-env``, with the adapter and with the vec env:
   env-steps/s of the whole ``learn`` (rollouts and updates) and the env's share of a rollout step
   (time in the env's ``step`` over the rollout's time).

    OMP_NUM_THREADS=1 python benchmarks/smax_throughput.py

Prints the tables and writes ``benchmarks/results/smax_throughput.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sb3_rpmat import experiment, make_model  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "smax_throughput.json"
#: variant name -> ``--vec-env`` value
VARIANTS = {"vec (jax)": "jax", "adapter dummy": "dummy", "adapter batched": "batched"}


def random_valid(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One available action per agent, uniformly: ``mask`` ``(n_envs, n_agents, A)`` -> ``(n_envs, n_agents)``."""
    return (rng.random(mask.shape) * mask).argmax(axis=-1)


def stepping(env: str, n_envs: int, rounds: int, env_steps_per_round: int) -> dict[str, float]:
    """Median env-steps/s of each variant over ``rounds`` interleaved rounds."""
    venvs = {name: experiment.make_env(env, {}, n_envs, seed=0, vec_env=kind) for name, kind in VARIANTS.items()}
    rng = np.random.default_rng(0)
    obs = {}
    for name, venv in venvs.items():  # warm-up: compilation (in the workers too), untimed
        obs[name] = venv.reset()
        for _ in range(2):
            obs[name] = venv.step(random_valid(obs[name]["action_mask"], rng))[0]
    steps = max(2, env_steps_per_round // n_envs)
    rates: dict[str, list[float]] = {name: [] for name in venvs}
    names = list(venvs)
    for r in range(rounds):
        for name in names[r % len(names):] + names[: r % len(names)]:
            venv, seconds = venvs[name], 0.0
            for _ in range(steps):
                action = random_valid(obs[name]["action_mask"], rng)
                t0 = time.perf_counter()
                obs[name] = venv.step(action)[0]
                seconds += time.perf_counter() - t0
            rates[name].append(steps * n_envs / seconds)
    for venv in venvs.values():
        venv.close()
    return {name: float(np.median(r)) for name, r in rates.items()}


def breakdown(env: str, n_envs: int, rounds: int, calls: int = 50) -> dict[str, float]:
    """Median ms per call (process CPU time): jaxmarl's vmapped ``step_env`` and ``reset``, a whole vec env step."""
    import jax

    from envs.smax_vec import SMAXVecEnv

    venv = SMAXVecEnv(env, n_envs)
    core = venv.proto.par_env._core.env
    agents = list(core.agents)
    keys = jax.random.split(jax.random.PRNGKey(0), n_envs)
    _, states = jax.vmap(core.reset)(keys)
    rng = np.random.default_rng(0)
    venv.seed(0)
    obs = venv.reset()
    actions = jax.numpy.asarray(random_valid(obs["action_mask"], rng), dtype=jax.numpy.int32)

    def one(key: Any, state: Any, act: Any) -> Any:
        return core.step_env(key, state, {a: act[i] for i, a in enumerate(agents)})

    step_env, reset = jax.jit(jax.vmap(one)), jax.jit(jax.vmap(core.reset))
    def vec_step() -> None:
        nonlocal obs
        obs = venv.step(random_valid(obs["action_mask"], rng))[0]

    parts = {
        "jaxmarl step_env": lambda: jax.block_until_ready(step_env(keys, states, actions)),
        "jaxmarl reset": lambda: jax.block_until_ready(reset(keys)),
        "SMAXVecEnv.step": vec_step,
    }
    for fn in parts.values():  # compile, untimed
        fn()
    times: dict[str, list[float]] = {k: [] for k in parts}
    names = list(parts)
    for r in range(rounds):
        for name in names[r % len(names):] + names[: r % len(names)]:
            t0 = time.process_time()
            for _ in range(calls):
                parts[name]()
            times[name].append((time.process_time() - t0) / calls * 1e3)
    venv.close()
    return {name: float(np.median(t)) for name, t in times.items()}


class EnvTimer(VecEnvWrapper):
    """Adds up the seconds spent in the wrapped env's ``step``."""

    def __init__(self, venv: VecEnv) -> None:
        super().__init__(venv)
        self.seconds = 0.0

    def step_async(self, actions: np.ndarray) -> None:
        t0 = time.perf_counter()
        self.venv.step_async(actions)
        self.seconds += time.perf_counter() - t0

    def step_wait(self) -> Any:
        t0 = time.perf_counter()
        out = self.venv.step_wait()
        self.seconds += time.perf_counter() - t0
        return out

    def reset(self) -> Any:
        return self.venv.reset()


class RolloutTimer(BaseCallback):
    """Adds up the seconds of the rollouts and the env's seconds inside them."""

    def __init__(self, timer: EnvTimer) -> None:
        super().__init__()
        self.timer, self.rollout_s, self.env_s = timer, 0.0, 0.0
        self._t0 = self._env0 = 0.0

    def _on_rollout_start(self) -> None:
        self._t0, self._env0 = time.perf_counter(), self.timer.seconds

    def _on_rollout_end(self) -> None:
        self.rollout_s += time.perf_counter() - self._t0
        self.env_s += self.timer.seconds - self._env0

    def _on_step(self) -> bool:
        return True


def learning(algo: str, env: str, kind: str, rollouts: int) -> dict[str, float]:
    """``learn`` env-steps/s and the env's share of the rollouts with ``--vec-env kind``."""
    hp = experiment.load_hyperparams(algo, env)
    algo_kwargs, policy_kwargs = experiment.model_kwargs(hp)
    n_envs, n_steps = int(hp["n_envs"]), int(algo_kwargs["n_steps"])
    venv = experiment.make_env(env, hp.get("env_kwargs") or {}, n_envs, seed=0, vec_env=kind)
    venv.reset()
    venv.step(random_valid(venv.reset()["action_mask"], np.random.default_rng(0)))  # compile, untimed
    timer = EnvTimer(venv)
    model = make_model(algo, timer, policy_kwargs, seed=0, device="cpu", verbose=0, **algo_kwargs)
    callback = RolloutTimer(timer)
    t0 = time.perf_counter()
    model.learn(rollouts * n_envs * n_steps, callback=callback)
    seconds = time.perf_counter() - t0
    venv.close()
    return {"learn_env_steps_per_s": model.num_timesteps / seconds, "env_share_of_rollout": callback.env_s
            / callback.rollout_s, "rollout_env_steps_per_s": model.num_timesteps / callback.rollout_s}


def main(args: argparse.Namespace) -> dict[str, Any]:
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    th.set_num_threads(1)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).parent).stdout.strip()
    res: dict[str, Any] = {"commit": commit, "date": time.strftime("%Y-%m-%d %H:%M"), "core": core,
                           "machine": platform.machine(), "python": platform.python_version(),
                           "torch": th.__version__, "load_at_start": list(os.getloadavg()), "stepping": [],
                           "learn": {}}
    print(f"SMAX env-steps/s, random valid actions, one core (commit {commit}, load {os.getloadavg()[0]:.1f})")
    head = f"{'env':<20}{'n_envs':>7}" + "".join(f"{n:>17}" for n in VARIANTS) + f"{'vec/dummy':>11}{'vec/batched':>12}"
    if args.n_envs:
        print(head)
    for env in args.envs:
        for n in args.n_envs:
            rates = stepping(env, n, args.rounds, args.env_steps_per_round)
            row = {"env": env, "n_envs": n, **rates}
            res["stepping"].append(row)
            vec, dummy, batched = (rates[k] for k in VARIANTS)
            print(f"{env:<20}{n:>7}" + "".join(f"{rates[k]:>17,.0f}" for k in VARIANTS)
                  + f"{vec / dummy:>10.1f}x{vec / batched:>11.1f}x", flush=True)
    if args.breakdown_envs > 0:
        print(f"\nms per call at {args.breakdown_envs} envs (process CPU time; jaxmarl's functions jitted and vmapped)")
        print(f"{'env':<20}{'jaxmarl step_env':>18}{'jaxmarl reset':>15}{'SMAXVecEnv.step':>17}{'step_env share':>16}")
        res["breakdown"] = []
        for env in args.envs:
            parts = breakdown(env, args.breakdown_envs, args.rounds)
            res["breakdown"].append({"env": env, "n_envs": args.breakdown_envs, **parts})
            step_env, reset, whole = parts["jaxmarl step_env"], parts["jaxmarl reset"], parts["SMAXVecEnv.step"]
            print(f"{env:<20}{step_env:>18.2f}{reset:>15.2f}{whole:>17.2f}{step_env / whole:>15.0%}", flush=True)
    if args.learn_rollouts > 0:
        print(f"\n{args.learn_algo}.learn on {args.learn_env}, {args.learn_rollouts} rollouts of the preset's layout")
        print(f"{'vec env':<12}{'learn env-steps/s':>19}{'rollout env-steps/s':>21}{'env share of rollout':>22}")
        for kind in ("dummy", "jax"):
            out = learning(args.learn_algo, args.learn_env, kind, args.learn_rollouts)
            res["learn"][kind] = out
            print(f"{kind:<12}{out['learn_env_steps_per_s']:>19,.0f}{out['rollout_env_steps_per_s']:>21,.0f}"
                  f"{out['env_share_of_rollout']:>21.0%}", flush=True)
    res["load_at_end"] = list(os.getloadavg())
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
        print(f"wrote {args.out}")
    return res


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["smax_3m", "smax_3s5z_vs_3s6z"], help="registered SMAX envs")
    p.add_argument("--n-envs", nargs="*", type=int, default=[8, 32, 128], help="numbers of envs (none: no table)")
    p.add_argument("--rounds", type=int, default=5, help="interleaved rounds per cell")
    p.add_argument("--env-steps-per-round", type=int, default=1024, help="env steps per variant and round")
    p.add_argument("--breakdown-envs", type=int, default=32, help="envs for the step breakdown (0 skips it)")
    p.add_argument("--learn-algo", default="rpmat", help="preset for the learn measurement")
    p.add_argument("--learn-env", default="smax_3s5z_vs_3s6z", help="env for the learn measurement")
    p.add_argument("--learn-rollouts", type=int, default=2, help="rollouts per learn (0 skips it)")
    p.add_argument("--out", default=str(RESULTS), help="JSON file ('' skips writing)")
    return p.parse_args(argv)


if __name__ == "__main__":
    main(parse_args())
