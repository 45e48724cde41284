"""Action generation: the policy's rollout forward with the KV cache vs MAT-style full-prefix recompute.

One call is ``RPMATPolicy.act`` on a batch of joint observations: encoder, role vectors (read
from the GRU states ``advance_memory`` carries: the run of the window, or the recurrent state),
RGCA scores, Plackett-Luce order and the autoregressive decoder (the MAT preset has a fixed order
and no role encoder or scorer). The role GRU's own step happens in ``advance_memory``, once
per env step; the "rollout step" lines time ``advance_memory`` + ``act`` in both modes too.
The two decoding modes of the same weights take turns in interleaved rounds
(``cache``: the library's decoding, keys/values kept, one token per position; ``recompute``: the
decoder rerun on the whole prefix at every position, as the official MAT does, from
``sb3_rpmat/nn/recompute.py``). The calls are timed as a
rollout makes them, inside ``decoder.fixed_weights()``: the cached mode folds its weights once
(the split reports that one-off cost as ``fold``; outside a rollout every call pays it).
Sizes are ant8x1's (obs 40, act 1, n_embd 64, 1 block, 1 head);
observations are synthetic tensors with the joint env's keys, so any ``n_agents`` works.

    python benchmarks/generation.py              # n = 8, 32; batch 8 and 40; ~1 min
    python benchmarks/generation.py --quick      # a few seconds

Writes ``benchmarks/results/generation.json``. Targets it prints against: cache/recompute <= 0.6 at
n = 8 and <= 0.35 at n = 32 (RPMAT, batch 8); cache time at n = 32 <= 5x the time at n = 8.
"""

from __future__ import annotations

import argparse
import contextlib
from typing import Any

import numpy as np
import torch as th
from common import check, interleaved, median_ratio, parser, preset, print_table, setup, synchronize, write_json
from gymnasium import spaces

from sb3_rpmat.common.kernels import native_kernels
from sb3_rpmat.nn.recompute import generate_recomputed, recomputing
from sb3_rpmat.plackett_luce import PlackettLuce
from sb3_rpmat.policies import RPMATPolicy
from sb3_rpmat.presets import get_spec
from sb3_rpmat.role_memory import RoleMemory

OBS_DIM, ACT_DIM, STATE_DIM = 40, 1, 105  # ant8x1
MODES = ("cache", "recompute")
#: the official MAT's acting call measured on a 2-core CPU, one thread (docs/performance.md): (n_agents, batch) -> ms
OFFICIAL_MAT_MS = {(8, 8): 5.9, (8, 40): 10.1, (32, 8): 35.2}


def joint_spaces(n: int) -> tuple[spaces.Dict, spaces.Box]:
    """The joint env's spaces for ``n`` agents at ant8x1's sizes."""
    inf = np.float32(np.inf)
    obs = spaces.Dict({
        "obs": spaces.Box(-inf, inf, (n, OBS_DIM), np.float32),
        "state": spaces.Box(-inf, inf, (STATE_DIM,), np.float32),
        "alive": spaces.Box(0.0, 1.0, (n,), np.float32),
        "action_mask": spaces.Box(0.0, 1.0, (n, ACT_DIM), np.float32),
    })
    return obs, spaces.Box(-1.0, 1.0, (n, ACT_DIM), np.float32)


def observations(n: int, batch: int, device: th.device, seed: int = 0) -> dict[str, th.Tensor]:
    g = th.Generator().manual_seed(seed)
    return {
        "obs": th.randn(batch, n, OBS_DIM, generator=g).to(device),
        "state": th.randn(batch, STATE_DIM, generator=g).to(device),
        "alive": th.ones(batch, n, device=device),
        "action_mask": th.ones(batch, n, ACT_DIM, device=device),
    }


def build(algo: str, n: int, device: th.device, seed: int = 0) -> RPMATPolicy:
    """The preset's policy; both decoding modes share these weights (:func:`decoding` switches)."""
    obs_space, act_space = joint_spaces(n)
    th.manual_seed(seed)
    name, overrides = preset(algo)  # "rpmat:tokens=action": a preset with policy keywords over its own
    policy = RPMATPolicy(obs_space, act_space, lambda _: 1e-4, **{**get_spec(name).policy_kwargs, **overrides})
    policy.set_training_mode(False)
    return policy.to(device)


def full_history(policy: RPMATPolicy, obs: dict[str, th.Tensor]) -> RoleMemory | None:
    """A role memory of ``history_len`` steps, all of the current episode (the steady state of a rollout)."""
    memory = None
    for t in range(policy.history_len):
        starts = th.full((obs["obs"].shape[0],), t == 0, device=obs["obs"].device)
        memory = policy.advance_memory(memory, obs["obs"], starts)
    return memory


def decoding(policy: RPMATPolicy, mode: str) -> contextlib.AbstractContextManager:
    """Context in which the policy's ``act`` decodes with the cache (the library) or MAT-style."""
    return recomputing(policy.decoder) if mode == "recompute" else contextlib.nullcontext()


def generate(policy: RPMATPolicy, mode: str, o_hat: th.Tensor, order: th.Tensor, mask: th.Tensor):
    """The decoder's ``generate`` alone, in one of the two modes."""
    if mode == "recompute":
        return generate_recomputed(policy.decoder, o_hat, order, mask)
    return policy.decoder.generate(o_hat, order, mask)


def act_fn(policy: RPMATPolicy, mode: str, obs, memory, device: th.device):
    def run() -> None:
        with decoding(policy, mode):
            policy.act(obs, memory)
        synchronize(device)

    return run


def step_fn(policy: RPMATPolicy, mode: str, obs, memory, device: th.device):
    """A whole rollout step of the policy: ``advance_memory`` (the role GRU's step) + ``act``."""
    starts = th.zeros(obs["obs"].shape[0], dtype=th.bool, device=obs["obs"].device)

    def run() -> None:
        with decoding(policy, mode):
            policy.act(obs, policy.advance_memory(memory, obs["obs"], starts))
        synchronize(device)

    return run


def agreement(policy: RPMATPolicy, obs, memory) -> float:
    """Largest difference between the two modes' log-probs (same seed: same order and noise)."""
    outs = []
    for mode in MODES:
        th.manual_seed(123)
        with decoding(policy, mode):
            outs.append(policy.act(obs, memory))
    return max(float((outs[0].agent_log_probs - outs[1].agent_log_probs).abs().max()),
               float((outs[0].actions - outs[1].actions).abs().max()))


def parts(policy: RPMATPolicy, obs, memory, device: th.device, rounds: int) -> dict[str, float]:
    """Median ms of the pieces of one RPMAT ``act`` call (where the time goes), with the kernels ``act`` uses."""
    with th.no_grad(), native_kernels():
        o_hat, _, g, _, _, scores = policy._encode(obs, memory, None, True)
        order = PlackettLuce(scores).sample() if scores is not None else None
        if order is None:
            order = th.arange(policy.n_agents, device=device).expand(o_hat.shape[0], -1)
        mask = obs["action_mask"]

        def sync(fn):
            def run():
                with native_kernels():
                    fn()
                synchronize(device)
            return run

        variants = {
            "encoder": sync(lambda: policy.encoder(obs["obs"])),
            "roles+scores": sync(lambda: policy._encode(obs, memory, None, True)),
            "decoder cache": sync(lambda: generate(policy, "cache", o_hat, order, mask)),
            "decoder recompute": sync(lambda: generate(policy, "recompute", o_hat, order, mask)),
            "act cache": act_fn(policy, "cache", obs, memory, device),
            "fold": sync(lambda: policy.decoder.incremental(o_hat.shape[0], o_hat.shape[1], o_hat)),
        }
        with policy.decoder.fixed_weights():
            times = interleaved(variants, rounds, calls=2)
    out = {k: float(np.median(v)) * 1e3 for k, v in times.items()}
    out["roles+scores"] -= out["encoder"]  # _encode runs the encoder too
    # the rest of a cached act call: the order's Plackett-Luce sample and log-prob, outputs
    out["rest"] = out.pop("act cache") - out["encoder"] - out["roles+scores"] - out["decoder cache"]
    return out


def memory_comparison(agents: list[int], device: th.device, rounds: int) -> list[dict[str, Any]]:
    """RPMAT's rollout step (``advance_memory`` + cached ``act``, batch 8) with the window vs the
    recurrent role memory, interleaved; ratio = recurrent time / window time."""
    rows = []
    for n in agents:
        variants, setups = {}, {}
        for algo in ("rpmat_window", "rpmat"):
            policy = build(algo, n, device)
            obs = observations(n, 8, device)
            memory = full_history(policy, obs)
            starts = th.zeros(8, dtype=th.bool, device=device)
            setups[algo] = (policy, obs, memory, starts)

            def run(setup=setups[algo]) -> None:
                policy, obs, memory, starts = setup
                with th.no_grad():
                    advanced = policy.advance_memory(memory, obs["obs"], starts)
                policy.act(obs, advanced)
                synchronize(device)

            variants[algo] = run
        times = interleaved(variants, rounds, calls=2)
        rows.append({"n_agents": n, "batch": 8,
                     "window ms": float(np.median(times["rpmat_window"])) * 1e3,
                     "recurrent ms": float(np.median(times["rpmat"])) * 1e3,
                     "recurrent / window": median_ratio(times["rpmat"], times["rpmat_window"])})
    return rows


def ops_per_position(n: int, batch: int, device: th.device) -> dict[str, float]:
    """Top-level tensor operations (``torch.profiler``) one decoder ``generate`` dispatches per position.

    At these sizes a decoding position costs about its number of dispatched operations.
    """
    from torch.profiler import profile

    policy = build("mat", n, device)
    obs = observations(n, batch, device)
    with th.no_grad():
        o_hat, _ = policy.encoder(obs["obs"])
    order = th.arange(n, device=device).expand(batch, -1)
    out = {}
    for mode in MODES:
        with policy.decoder.fixed_weights():  # as in a rollout: the weights folded by the first call
            generate(policy, mode, o_hat, order, obs["action_mask"])
            with profile() as prof:
                generate(policy, mode, o_hat, order, obs["action_mask"])
        top = [e for e in prof.events() if e.cpu_parent is None and e.name.startswith("aten::")]
        out[mode] = len(top) / n
    return out


def main(args: argparse.Namespace) -> dict[str, Any]:
    device = setup(args)
    rounds = 5 if args.quick else args.rounds
    batches = [8] if args.quick else args.batches
    cases = [(algo, n, b) for algo in args.algos for n in args.agents for b in batches]
    rows: list[dict[str, Any]] = []
    samples: dict[tuple, np.ndarray] = {}
    diffs: dict[str, float] = {}
    breakdown: dict[str, dict[str, float]] = {}
    step_ratios: dict[str, dict[str, float]] = {}
    for algo, n, batch in cases:
        policy = build(algo, n, device)
        obs = observations(n, batch, device)
        memory = full_history(policy, obs)
        diffs[f"{algo}/n={n}/batch={batch}"] = agreement(policy, obs, memory)
        calls = max(1, int(round(8 * 8 / (n * batch) * 4)))  # a few calls per sample at the small sizes
        with policy.decoder.fixed_weights():  # as in a rollout: the cached mode folds its weights once
            times = interleaved({m: act_fn(policy, m, obs, memory, device) for m in MODES}, rounds, calls)
        for mode in MODES:
            samples[(algo, n, batch, mode)] = times[mode]
        if algo in ("rpmat_window", "rpmat") and batch == 8:
            breakdown[f"{algo} n={n}"] = parts(policy, obs, memory, device, max(3, rounds // 2))
            with policy.decoder.fixed_weights():
                step_times = interleaved({m: step_fn(policy, m, obs, memory, device) for m in MODES},
                                         rounds, calls)
            step_ratios[f"{algo} n={n}"] = {
                "cache ms": float(np.median(step_times["cache"])) * 1e3,
                "recompute ms": float(np.median(step_times["recompute"])) * 1e3,
                "ratio": median_ratio(step_times["cache"], step_times["recompute"]),
            }
        for mode in MODES:
            ms = float(np.median(times[mode])) * 1e3
            rows.append({
                "algorithm": algo, "n_agents": n, "batch": batch, "decode": mode, "ms/call": ms,
                "env-steps/s": batch / ms * 1e3,
                "ratio": median_ratio(times[mode], times["recompute"]),
                "official MAT ms": OFFICIAL_MAT_MS.get((n, batch)) if (algo, mode) == ("mat", "recompute") else None,
            })
    # scaling in n: cache-mode time at the largest n over the time at the smallest, per algorithm/batch
    n_lo, n_hi = min(args.agents), max(args.agents)
    for row in rows:
        lo = samples.get((row["algorithm"], n_lo, row["batch"], row["decode"]))
        if lo is not None and row["n_agents"] == n_hi and n_hi != n_lo:
            hi = samples[(row["algorithm"], n_hi, row["batch"], row["decode"])]
            row[f"vs n={n_lo}"] = float(np.median(hi) / np.median(lo))

    print(f"policy act(), {device}, {th.get_num_threads()} thread(s), median of {rounds} interleaved rounds; "
          "ratio = time / recompute time of the same weights")
    print_table(rows, extra=("decode", f"vs n={n_lo}", "official MAT ms"))
    for key, d in breakdown.items():
        print(f"  RPMAT act() split, batch 8, {key} (ms): " + ", ".join(f"{p} {v:.2f}" for p, v in d.items())
              + f"; decoder alone cache/recompute {d['decoder cache'] / d['decoder recompute']:.3f}")
    for key, d in step_ratios.items():
        print(f"  rollout step (advance_memory + act), batch 8, {key}: cache {d['cache ms']:.2f} ms, recompute "
              f"{d['recompute ms']:.2f} ms, ratio {d['ratio']:.3f}")
    print(f"  cache vs recompute max |difference| (log-probs, actions): {max(diffs.values()):.2e}")
    ops = {f"n={n}": ops_per_position(n, 8, device) for n in args.agents}
    for key, d in ops.items():
        print(f"  decoder generate(), batch 8, {key}: top-level tensor ops per position: "
              + ", ".join(f"{m} {v:.1f}" for m, v in d.items()))
    memory = []
    if {"rpmat_window", "rpmat"} <= set(args.algos):
        memory = memory_comparison(args.agents, device, rounds)
        for row in memory:
            print(f"  role memory, rollout step (advance_memory + act), n={row['n_agents']}, batch 8: window "
                  f"{row['window ms']:.2f} ms, recurrent {row['recurrent ms']:.2f} ms, "
                  f"recurrent / window {row['recurrent / window']:.3f}")
    targets = []

    def ratio(algo: str, n: int, batch: int = 8) -> float:
        return median_ratio(samples[(algo, n, batch, "cache")], samples[(algo, n, batch, "recompute")])

    for algo in ("rpmat_window", "rpmat"):
        if (algo, 8, 8, "cache") in samples:
            targets.append(check(f"{algo} cache/recompute, n=8, batch 8", ratio(algo, 8), 0.6))
        if (algo, 32, 8, "cache") in samples:
            targets.append(check(f"{algo} cache/recompute, n=32, batch 8", ratio(algo, 32), 0.35))
        if (algo, 8, 8, "cache") in samples and (algo, 32, 8, "cache") in samples:
            scaling = np.median(samples[(algo, 32, 8, "cache")]) / np.median(samples[(algo, 8, 8, "cache")])
            targets.append(check(f"{algo} cache time n=32 / n=8, batch 8", float(scaling), 5.0))
    payload = {"args": vars(args), "rows": rows, "targets": targets, "rpmat_act_split_ms": breakdown,
               "cache_vs_recompute_max_abs_diff": diffs, "decoder_ops_per_position": ops,
               "role_memory_rollout_step": memory, "rollout_step_cache_vs_recompute": step_ratios}
    write_json("generation", args, payload)
    return payload


if __name__ == "__main__":
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--algos", nargs="+", default=["rpmat_window", "rpmat", "mat"],
                   help="presets (sb3_rpmat.presets.ALGOS), optionally with policy keywords: rpmat:tokens=action")
    p.add_argument("--agents", nargs="+", type=int, default=[8, 32], help="numbers of agents")
    p.add_argument("--batches", nargs="+", type=int, default=[8, 40], help="batch sizes (envs per call)")
    p.add_argument("--rounds", type=int, default=21, help="interleaved rounds (medians over them)")
    main(p.parse_args())
