"""MAT's initialisation and the ablations' greedy acting (what they were trained with)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch as th
from conftest import TRANSFORMER_PRESETS, make_order_game
from scipy import stats
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import DummyVecEnv

import envs
from sb3_rpmat import make_model
from sb3_rpmat.nn.init import ACTIVATION_GAIN, OUTPUT_GAIN, mat_init_


def _obs_batch(env, n: int, seed: int = 0) -> dict[str, th.Tensor]:
    """``n`` observations of a random-action trajectory, stacked as a batch."""
    rows = []
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    for _ in range(n):
        rows.append(obs)
        obs, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            obs, _ = env.reset()
    return obs_as_tensor({k: np.stack([r[k] for r in rows]) for k in rows[0]}, "cpu")


def test_mat_init_gains_and_zero_biases() -> None:
    """Linear layers an activation follows get sqrt(2), the rest 0.01 (orthogonal: W W^T = g^2 I); biases 0."""
    net = th.nn.Sequential(th.nn.Linear(6, 6), th.nn.GELU(), th.nn.Linear(6, 6), th.nn.LayerNorm(6))
    gru = th.nn.GRU(6, 6)
    holder = th.nn.ModuleDict({"net": net, "gru": gru})
    before = gru.weight_ih_l0.detach().clone()
    mat_init_(holder)
    for layer, gain in ((net[0], ACTIVATION_GAIN), (net[2], OUTPUT_GAIN)):
        w = layer.weight.detach()
        th.testing.assert_close(w @ w.T, gain**2 * th.eye(6), atol=1e-5, rtol=1e-4)
        assert th.count_nonzero(layer.bias) == 0
    assert th.equal(gru.weight_ih_l0, before)  # the GRU keeps its own init


@pytest.mark.parametrize("preset", TRANSFORMER_PRESETS)
def test_initial_continuous_actions_are_near_zero(preset: str) -> None:
    """On ant8x1, the untrained deterministic actions are ~0 (standing still), as with MAT's init."""
    env = envs.make_env("ant8x1")
    model = make_model(preset, DummyVecEnv([lambda: env]), seed=0, policy_kwargs=dict(n_embd=64))
    obs = _obs_batch(env, 64)
    actions = model.policy.act(obs, model.policy.advance_memory(None, obs["obs"], None), deterministic=True)
    mean_abs = float(actions.actions.abs().mean())
    assert mean_abs < 0.02, mean_abs
    torch_init = make_model(preset, DummyVecEnv([lambda: env]), seed=0, policy_kwargs=dict(n_embd=64, init="torch"))
    out = torch_init.policy.act(obs, torch_init.policy.advance_memory(None, obs["obs"], None), True)
    assert float(out.actions.abs().mean()) > 5 * mean_abs  # the check would catch PyTorch's defaults
    env.close()


@pytest.mark.parametrize("preset", TRANSFORMER_PRESETS)
def test_initial_discrete_policies_are_near_uniform(preset: str) -> None:
    """Every agent's untrained action distribution has entropy within 5% of log(k); orders near uniform."""
    env = make_order_game(n_agents=3, n_symbols=5)
    model = make_model(preset, DummyVecEnv([lambda: env]), seed=0, policy_kwargs=dict(n_embd=32, history_len=4))
    obs = _obs_batch(env, 64)
    policy = model.policy
    memory = policy.advance_memory(None, obs["obs"], None)
    out = policy.act(obs, memory)
    with th.no_grad():
        ev = policy.evaluate(obs, out.actions, out.order, memory, role_noise=out.role_noise)
    assert float(ev.agent_entropy.min()) >= 0.95 * math.log(5), ev.agent_entropy.min()
    if policy.learns_order:  # scores ~ sigmoid(0): Plackett-Luce near uniform over the 3! orders
        assert float(ev.order_entropy.min()) >= 0.95 * math.log(6)


def _greedy_orders(preset: str, steps: int) -> tuple[th.Tensor, th.Tensor | None]:
    env = make_order_game(n_agents=3, n_symbols=3)
    model = make_model(preset, DummyVecEnv([lambda: env]), seed=0, policy_kwargs=dict(n_embd=32, history_len=4))
    obs = _obs_batch(env, steps)
    th.manual_seed(1)
    out = model.policy.act(obs, model.policy.advance_memory(None, obs["obs"], None), deterministic=True)
    return out.order, out.roles


def test_greedy_mat_random_orders_are_uniform_over_all_orders() -> None:
    """MAT-Random evaluated greedily keeps a uniformly random order (chi-square over the 3! orders)."""
    orders, _ = _greedy_orders("mat_random", 3000)
    perms = list(itertools.permutations(range(3)))
    counts = np.array([(orders == th.tensor(p)).all(-1).sum().item() for p in perms])
    assert counts.sum() == 3000
    assert stats.chisquare(counts).pvalue > 1e-3, counts
    mat_orders, _ = _greedy_orders("mat", 50)
    assert (mat_orders == th.arange(3)).all()  # MAT itself stays in index order


def test_greedy_rpmat_random_roles_are_random_one_hot() -> None:
    """RPMAT-Random evaluated greedily feeds one-hot roles drawn uniformly, as in training (not 1/d)."""
    _, roles = _greedy_orders("rpmat_random", 2000)
    assert roles is not None
    assert th.all((roles == 0) | (roles == 1)) and th.all(roles.sum(-1) == 1)
    counts = roles.reshape(-1, roles.shape[-1]).sum(0).numpy()
    assert stats.chisquare(counts).pvalue > 1e-3, counts


@pytest.mark.parametrize("algo", ["mat", "mappo"])
def test_bounded_std_starts_as_mat_and_never_exceeds_the_bound(algo: str) -> None:
    """std_bound=0.5: std = 0.5 sigmoid(p) starts at exp(log_std_init) and stays below 0.5 however hard it is pushed."""
    from conftest import make_toy_reach

    model = make_model(algo, DummyVecEnv([make_toy_reach]), seed=0,
                       policy_kwargs=dict(std_bound=0.5, log_std_init=-1.0))
    head = model.policy.decoder.action_head if algo == "mat" else model.policy.action_head
    assert "std_logit" in dict(head.named_parameters()) and "log_std" not in dict(head.named_parameters())
    th.testing.assert_close(head.log_std.exp(), th.full_like(head.log_std, math.exp(-1.0)))
    opt = th.optim.SGD([head.std_logit], lr=100.0)
    for _ in range(50):  # maximise the std
        opt.zero_grad()
        (-head.log_std.sum()).backward()
        opt.step()
    assert float(head.log_std.exp().max()) <= 0.5
    with pytest.raises(ValueError, match="std_bound"):
        make_model(algo, DummyVecEnv([make_toy_reach]), policy_kwargs=dict(std_bound=0.3, log_std_init=-1.0))
