"""Google Research Football: ``learn`` env-steps/s per preset and vectorised env, beside the simulator.

Two measurements on one scenario (``grf_3v1`` by default):

1. the simulator alone: one ``envs.make_env(name)`` stepped with uniformly random actions,
   resets included (env-steps/s, one process);
2. ``learn`` for ``--rollouts`` rollouts of each preset's own section (``n_envs`` x ``n_steps``,
   minibatches and epochs as ``train.py`` would use them) under each ``--vec-env`` choice:
   ``dummy`` (every env in the learner's process), ``subproc`` (one process per env) and
   ``batched`` (one worker process per core, holding several envs each; laid out as ``train.py``
   lays it out for the preset). Reported: env-steps/s of the whole ``learn`` (rollouts and
   updates), of the rollouts alone, and the hours one million env steps takes at that rate.

The machine's cores are shared by everything that runs, so run it alone:

    python benchmarks/grf_throughput.py                       # rpmat, mat, mappo; about 10 min
    python benchmarks/grf_throughput.py --presets mat --vec-envs dummy batched --rollouts 1

Prints the table and writes ``benchmarks/results/grf_throughput.json``. Needs the football extra
(``make extras``).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import sb3_rpmat  # noqa: E402,F401,I001  (first: it drops gym's import-time notice, which SB3 would trigger)
import numpy as np  # noqa: E402
from common import parser, setup, write_json  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402

import envs  # noqa: E402
from sb3_rpmat import experiment, make_model  # noqa: E402
from sb3_rpmat.presets import get_spec  # noqa: E402


class RolloutClock(BaseCallback):
    """Adds up the wall seconds spent collecting rollouts."""

    def __init__(self) -> None:
        super().__init__()
        self.seconds, self._t0 = 0.0, 0.0

    def _on_rollout_start(self) -> None:
        self._t0 = time.perf_counter()

    def _on_rollout_end(self) -> None:
        self.seconds += time.perf_counter() - self._t0

    def _on_step(self) -> bool:
        return True


def simulator(name: str, steps: int, seed: int = 0) -> float:
    """Env-steps/s of one joint env under random actions (resets counted in the time)."""
    env = envs.make_env(name)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


def learning(algo: str, name: str, vec_env: str, rollouts: int, device: Any) -> dict[str, Any]:
    """One preset under one vec env: ``learn`` and rollout env-steps/s."""
    hp = experiment.load_hyperparams(algo, name)
    algo_kwargs, policy_kwargs = experiment.model_kwargs(hp)
    n_envs, n_steps = int(hp["n_envs"]), int(algo_kwargs["n_steps"])
    overlap = get_spec(algo).algo.endswith(":RPMAT")
    venv = experiment.make_env(name, hp.get("env_kwargs") or {}, n_envs, seed=0, vec_env=vec_env, overlap=overlap)
    model = make_model(algo, venv, policy_kwargs, env_name=name, seed=0, device=device, verbose=0, **algo_kwargs)
    clock = RolloutClock()
    t0 = time.perf_counter()
    model.learn(rollouts * n_envs * n_steps, callback=clock)
    seconds = time.perf_counter() - t0
    venv.close()
    rate = model.num_timesteps / seconds
    return {"preset": algo, "vec_env": vec_env, "n_envs": n_envs, "n_steps": n_steps,
            "batch_size": int(algo_kwargs.get("batch_size", 64)), "n_epochs": int(algo_kwargs.get("n_epochs", 10)),
            "learn_steps_per_s": rate, "rollout_steps_per_s": model.num_timesteps / clock.seconds,
            "hours_per_1M": 1e6 / rate / 3600}


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--env", default="grf_3v1", help="a GRF scenario of the registry (default grf_3v1)")
    p.add_argument("--presets", nargs="+", default=["rpmat", "mat", "mappo"])
    p.add_argument("--vec-envs", nargs="+", default=["dummy", "subproc", "batched"],
                   choices=["dummy", "subproc", "batched"])
    p.add_argument("--rollouts", type=int, default=2, help="rollouts per learn call (default 2)")
    p.add_argument("--sim-steps", type=int, default=3000, help="random-action steps for the simulator's rate")
    args = p.parse_args()
    if args.quick:
        args.rollouts, args.sim_steps, args.presets, args.vec_envs = 1, 300, args.presets[:1], args.vec_envs[:1]
    if not args.env.startswith("grf_"):
        raise SystemExit(f"--env must be a GRF scenario (grf_*), got {args.env!r}")
    device = setup(args)
    sim = simulator(args.env, args.sim_steps)
    print(f"{args.env}: simulator alone, random actions: {sim:.0f} env-steps/s (one process)")
    rows = []
    for algo in args.presets:
        for vec_env in args.vec_envs:
            row = learning(algo, args.env, vec_env, args.rollouts, device)
            rows.append(row)
            print(f"  {algo:<8} {vec_env:<8} learn {row['learn_steps_per_s']:6.0f}/s  rollout "
                  f"{row['rollout_steps_per_s']:6.0f}/s  {row['hours_per_1M']:.2f} h per 1M", flush=True)
    print(f"\n{'preset':<8} {'vec env':<8} {'layout':>16} {'learn/s':>8} {'rollout/s':>10} {'h per 1M':>9}")
    for r in rows:
        layout = f"{r['n_envs']}x{r['n_steps']}/{r['batch_size']}x{r['n_epochs']}"
        print(f"{r['preset']:<8} {r['vec_env']:<8} {layout:>16} {r['learn_steps_per_s']:8.0f} "
              f"{r['rollout_steps_per_s']:10.0f} {r['hours_per_1M']:9.2f}")
    fastest = {algo: max((r for r in rows if r["preset"] == algo), key=lambda r: r["learn_steps_per_s"])["vec_env"]
               for algo in args.presets}
    print("fastest vec env per preset: " + ", ".join(f"{a}: {v}" for a, v in fastest.items()))
    write_json("grf_throughput", args, {"env": args.env, "simulator_steps_per_s": sim, "rows": rows,
                                        "fastest": fastest, "rollouts": args.rollouts,
                                        "median_learn_steps_per_s": float(np.median([r["learn_steps_per_s"]
                                                                                     for r in rows]))})


if __name__ == "__main__":
    main()
