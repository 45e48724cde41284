"""Roles that can take part: the distinct-role loss against duplicated prototypes, the usage
balance, Eq 7 over alive agents, hard roles whose greedy value training also feeds RGCA, the
order / role diagnostics, and the new options through save / load."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch as th
from conftest import TEST_ENVS
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv
from torch import nn

from sb3_rpmat import RPMAT, make_model
from sb3_rpmat.analysis.liveness import (
    liveness,
    order_liveness,
    read_liveness,
    role_liveness,
    save_liveness,
)
from sb3_rpmat.experiment.hyperparams import load_hyperparams
from sb3_rpmat.nn.role_encoder import UNIFORMITY_T, RoleEncoder, RoleOutput

pytestmark = pytest.mark.usefixtures("first_minibatch_measured")  # the tests read first_minibatch_deviation

SMALL = dict(n_steps=16, batch_size=32, n_epochs=1, learning_rate=1e-3)
SMALL_POLICY = dict(n_embd=32, history_len=4)


def _encoder_with(prototypes: list[list[float]]) -> RoleEncoder:
    encoder = RoleEncoder(obs_dim=2, n_roles=len(prototypes), hidden=len(prototypes[0]))
    encoder.prototype_mlp = nn.Identity()  # the prototypes are then the (normalised) seeds
    with th.no_grad():
        encoder.prototype_seed.copy_(th.tensor(prototypes))
    return encoder


def _tetrahedron() -> list[list[float]]:
    return [[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]]


def test_duplicated_prototypes_score_worse_than_spread_ones_under_the_uniformity_loss():
    """{a, a, -a, -a} and a regular tetrahedron have the same Eq 6 (a function of the centroid on
    unit vectors); the uniformity loss ranks the tetrahedron first, and below any set holding a pair."""
    collapsed = _encoder_with([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    spread = _encoder_with(_tetrahedron())
    assert collapsed.distinct_loss("paper").item() == pytest.approx(spread.distinct_loss("paper").item(), abs=1e-5)
    assert spread.distinct_loss("uniformity").item() < collapsed.distinct_loss("uniformity").item() - 1.0
    th.manual_seed(0)
    for _ in range(20):  # random sets of 4 unit vectors in 3-D: none beats the simplex
        random = _encoder_with(th.randn(4, 3).tolist())
        assert random.distinct_loss("uniformity").item() >= spread.distinct_loss("uniformity").item() - 1e-5


def test_uniformity_loss_by_hand():
    th.manual_seed(1)
    encoder = RoleEncoder(obs_dim=3, n_roles=5, hidden=6)
    with th.no_grad():
        raw = encoder.prototype_mlp(encoder.prototype_seed).double().numpy()
    unit = raw / np.linalg.norm(raw, axis=1, keepdims=True)
    terms = [math.exp(-UNIFORMITY_T * float(((unit[j] - unit[k]) ** 2).sum()))
             for j, k in itertools.permutations(range(5), 2)]
    assert encoder.distinct_loss("uniformity").item() == pytest.approx(math.log(np.mean(terms)), abs=1e-5)
    with pytest.raises(ValueError, match="distinct form"):
        encoder.distinct_loss("pairs")


def test_usage_balance_is_zero_only_for_uniform_usage_and_ignores_dead_agents():
    d = 4
    sharp = 20.0 * th.eye(d)  # agent-step i holds role i
    uniform_use = sharp.unsqueeze(0)  # (1, 4 agents, 4 roles): each role used by one agent
    assert RoleEncoder.balance_loss(uniform_use).item() == pytest.approx(0.0, abs=1e-6)
    one_role = th.zeros(1, d, d)
    one_role[..., 0] = 20.0  # every agent on role 0
    assert RoleEncoder.balance_loss(one_role).item() == pytest.approx(math.log(d), abs=1e-4)
    th.manual_seed(2)
    for _ in range(20):  # any other usage scores above the uniform one
        assert RoleEncoder.balance_loss(th.randn(3, 5, d) * 2).item() > 1e-4
    # dead agents: whatever their logits, they do not count
    alive = th.tensor([[1.0, 1.0, 1.0, 1.0, 0.0, 0.0]])
    logits = th.cat([uniform_use, one_role[:, :2]], dim=1)  # (1, 6, d): two dead agents on role 0
    assert RoleEncoder.balance_loss(logits, alive).item() == pytest.approx(0.0, abs=1e-6)
    assert RoleEncoder.balance_loss(logits).item() > 0.05


def test_consistency_loss_counts_alive_agents_only():
    """Eq 7 over alive agents: a dead agent's role change does not count, and the mean is over alive agents."""
    th.manual_seed(3)
    logits, prev = th.randn(2, 3, 4), th.randn(2, 3, 4)
    length = th.tensor([3, 3])
    alive = th.tensor([[1.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    p_now, p_prev = th.softmax(logits, -1), th.softmax(prev, -1)
    kl = (p_prev * (p_prev.log() - p_now.log())).sum(-1)  # (2, 3)
    expected = float((kl * alive).sum() / alive.sum())
    got = float(RoleEncoder.consistency_loss(RoleOutput(logits, prev, length), alive))
    assert got == pytest.approx(expected, rel=1e-5)
    changed = prev.clone()
    changed[0, 2] += 5.0  # the dead agents' previous roles
    changed[1, 1:] -= 5.0
    assert float(RoleEncoder.consistency_loss(RoleOutput(logits, changed, length), alive)) == pytest.approx(got,
                                                                                                           rel=1e-6)
    assert float(RoleEncoder.consistency_loss(RoleOutput(logits, changed, length))) != pytest.approx(got, rel=1e-3)


def test_hard_roles_greedy_value_is_a_value_training_feeds():
    """``role_assign="hard"``: every training value is a one-hot (the argmax of logits + noise),
    the greedy one is the argmax one-hot, i.e. the training value at zero noise, and the
    straight-through gradient reaches the logits."""
    encoder = RoleEncoder(obs_dim=2, n_roles=4, hidden=8, tau=0.5)
    th.manual_seed(4)
    logits = th.randn(64, 3, 4, requires_grad=True)
    noise = -th.log(-th.log(th.rand(64, 3, 4)))
    trained = encoder.assign(logits, noise, hard=True)
    assert th.equal(trained.detach(), nn.functional.one_hot((logits + noise).argmax(-1), 4).float())
    greedy = encoder.assign(logits.detach(), None, hard=True)
    assert th.equal(greedy, encoder.assign(logits.detach(), th.zeros_like(noise), hard=True))
    assert set(greedy.sum(-1).unique().tolist()) == {1.0} and set(greedy.unique().tolist()) == {0.0, 1.0}
    (trained * th.randn(4)).sum().backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0
    soft_greedy = encoder.assign(logits.detach(), None, hard=False)
    assert not set(soft_greedy.unique().tolist()) <= {0.0, 1.0}  # soft roles: a greedy value training never feeds


def _small(preset: str = "rpmat", env_kind: str = "discrete", **kwargs):
    venv = DummyVecEnv([TEST_ENVS[env_kind]] * 2)
    policy_kwargs = {**SMALL_POLICY, **kwargs.pop("policy_kwargs", {})}
    return make_model(preset, venv, seed=0, policy_kwargs=policy_kwargs, **{**SMALL, **kwargs})


@pytest.mark.parametrize("env_kind", ["discrete", "continuous"])
@pytest.mark.parametrize("preset,policy_kwargs", [
    ("rpmat", dict(role_assign="hard")),
    ("rpmat_window", dict(role_assign="hard", score_form="logit")),
    ("rpmat", dict(score_form="pmat", encoder_rank_grad=False)),
    ("pmat", dict(score_form="logit", score_scale=2.0)),
    ("rpmat_fix", dict(score_form="pmat")),
])
def test_first_minibatch_ratios_are_one_with_the_new_options(preset, policy_kwargs, env_kind):
    role_losses = dict(distinct_form="paper", balance_coef=0.1) if preset in ("rpmat", "rpmat_window") else {}
    model = _small(preset, env_kind, policy_kwargs=policy_kwargs, **role_losses)
    model.learn(32)
    assert max(model.first_minibatch_deviation.values()) <= 1e-5, model.first_minibatch_deviation


def test_acting_greedily_with_hard_roles_feeds_rgca_one_hots():
    model = _small(policy_kwargs=dict(role_assign="hard"))
    model.learn(32)
    obs = model.rollout_buffer.observations
    batch = {k: th.as_tensor(v[:8]) for k, v in obs.items()}
    for deterministic in (True, False):
        roles = model.policy.act(batch, deterministic=deterministic).roles
        assert th.equal(roles.sum(-1), th.ones(roles.shape[:2])) and set(roles.unique().tolist()) <= {0.0, 1.0}


def _acting_probe(monkeypatch, env_kind: str = "discrete"):
    """A briefly trained policy with near-uniform orders, 16 copies of one observation, and the list
    that records the ``deterministic`` flag of each decoding."""
    model = _small(env_kind=env_kind, policy_kwargs=dict(score_scale=0.1))
    model.learn(32)
    policy = model.policy
    obs = {k: th.as_tensor(v[:1]).expand(16, *v.shape[1:]) for k, v in model.rollout_buffer.observations.items()}
    decoded: list[bool] = []
    generate = policy.decoder.generate
    monkeypatch.setattr(policy.decoder, "generate", lambda *a, **k: decoded.append(a[3]) or generate(*a, **k))
    return policy, obs, decoded


def _distinct(policy, obs, deterministic: bool) -> tuple[int, int]:
    """Distinct orders and distinct role vectors among the 16 copies, from a fixed seed."""
    th.manual_seed(0)
    out = policy.act(obs, deterministic=deterministic)
    return len({tuple(o) for o in out.order.tolist()}), len({tuple(g.flatten().tolist()) for g in out.roles})


@pytest.mark.parametrize("env_kind", ["discrete", "continuous"])
def test_greedy_acting_keeps_the_named_parts_sampled_and_the_actions_greedy(env_kind, monkeypatch):
    policy, obs, decoded = _acting_probe(monkeypatch, env_kind)

    def distinct(parts: tuple[str, ...]) -> tuple[int, int]:
        policy.set_sample_when_greedy(parts)
        return _distinct(policy, obs, deterministic=True)

    assert distinct(()) == (1, 1)
    orders, roles = distinct(("order",))
    assert orders > 1 and roles == 1
    orders, roles = distinct(("roles",))
    assert roles > 1
    assert distinct(("roles", "order"))[0] > 1
    assert decoded == [True] * 4  # the actions stay greedy throughout
    with pytest.raises(ValueError, match="sample_when_greedy takes parts of"):
        policy.set_sample_when_greedy(("actions",))


def test_sampled_acting_keeps_the_named_parts_greedy_and_the_actions_sampled(monkeypatch):
    policy, obs, decoded = _acting_probe(monkeypatch)

    def distinct(parts: tuple[str, ...]) -> tuple[int, int]:
        policy.set_greedy_when_sampled(parts)
        return _distinct(policy, obs, deterministic=False)

    orders, roles = distinct(())
    assert orders > 1 and roles > 1  # as in training
    orders, roles = distinct(("order",))
    assert orders == 1 and roles > 1
    greedy, sampled = policy.act(obs, deterministic=True), policy.act(obs, deterministic=False)
    assert greedy.order[0].tolist() == sampled.order[0].tolist()  # the greedy order itself
    assert distinct(("order", "roles")) == (1, 1)
    assert decoded == [False, False, True, False, False]  # the actions stay sampled (greedy only when asked)
    with pytest.raises(ValueError, match="greedy_when_sampled takes parts of"):
        policy.set_greedy_when_sampled(("actions",))


def test_sample_when_greedy_is_saved_with_the_model(tmp_path):
    model = _small(policy_kwargs=dict(sample_when_greedy=["roles", "order"]))
    assert model.policy.sample_when_greedy == ("order", "roles")  # in GREEDY_SAMPLED's order
    model.save(tmp_path / "model.zip")
    assert PPO.load(tmp_path / "model.zip", device="cpu").policy.sample_when_greedy == ("order", "roles")


def test_new_options_round_trip_through_save_and_load(tmp_path):
    policy_kwargs = dict(score_form="logit", score_scale=2.5, role_assign="hard", encoder_rank_grad=False)
    model = _small(policy_kwargs=policy_kwargs, distinct_form="uniformity", balance_coef=0.3, clip_range_rank=0.15)
    model.learn(32)
    path = tmp_path / "model.zip"
    model.save(path)
    for loader in (RPMAT.load, PPO.load):
        loaded = loader(path, device="cpu")
        for key, value in policy_kwargs.items():
            assert getattr(loaded.policy, key) == value, key
    loaded = RPMAT.load(path, device="cpu")
    assert (loaded.distinct_form, loaded.balance_coef, loaded.clip_range_rank) == ("uniformity", 0.3, 0.15)
    defaults = RPMAT.load(_save_default(tmp_path), device="cpu")
    assert (defaults.policy.score_form, defaults.policy.role_assign) == ("logit", "soft")
    assert (defaults.distinct_form, defaults.clip_range_rank) == ("paper", 0.2)


def _save_default(tmp_path) -> str:
    path = str(tmp_path / "default.zip")
    _small().save(path)
    return path


def test_bad_new_options_fail_at_construction():
    with pytest.raises(ValueError, match="score_form must be one of"):
        _small(policy_kwargs=dict(score_form="softmax"))
    with pytest.raises(ValueError, match="role_assign must be one of"):
        _small(policy_kwargs=dict(role_assign="argmax"))
    with pytest.raises(ValueError, match="distinct_form must be one of"):
        _small(distinct_form="spread")
    with pytest.raises(ValueError, match="balance_coef"):
        _small(balance_coef=-1.0)


# ------------------------------------------------------------------------------ diagnostics
def test_order_diagnostics_of_uniform_and_sharp_orders():
    n = 4
    uniform = order_liveness(th.zeros(50, n), th.stack([th.randperm(n) for _ in range(50)]))
    assert uniform["entropy_share"] == pytest.approx(1.0, abs=1e-6)
    assert uniform["first_prob"] == pytest.approx(1 / n, abs=1e-6)
    sharp_logits = th.tensor([[30.0, 20.0, 10.0, 0.0]]).expand(10, -1)
    greedy = th.arange(n).expand(10, -1)
    sharp = order_liveness(sharp_logits, greedy)
    assert sharp["greedy_share"] == 1.0 and sharp["first_prob"] > 0.99 and sharp["entropy_share"] < 0.01
    reversed_orders = greedy.flip(-1)
    assert order_liveness(sharp_logits, reversed_orders)["greedy_share"] == 0.0
    big = order_liveness(th.zeros(400, 8), th.stack([th.randperm(8) for _ in range(400)]))  # chain-rule estimate
    assert big["entropy_share"] == pytest.approx(1.0, abs=1e-6)  # uniform: every step's entropy is exact


def test_role_diagnostics_count_alive_agent_steps_only():
    roles = nn.functional.one_hot(th.tensor([[0, 0, 1, 2], [0, 0, 3, 3]]), 4).float()  # (2, 4 agents, 4 roles)
    alive = th.tensor([[1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]])
    scores = th.tensor([[0.2, 0.4, 0.9, 0.9], [0.6, 0.8, 0.1, 0.1]])
    collapsed = role_liveness(roles, alive, scores)
    assert collapsed["active"] == 1.0 and collapsed["usage_entropy_share"] == pytest.approx(0.0, abs=1e-9)
    assert collapsed["score_0"] == pytest.approx(0.5) and math.isnan(collapsed["score_1"])
    everyone = role_liveness(roles, th.ones(2, 4))  # roles 0, 1, 2, 3 on 4, 1, 1, 2 of 8 agent-steps
    assert everyone["active"] == 4.0 and 0 < everyone["usage_entropy_share"] < 1
    rare = role_liveness(nn.functional.one_hot(th.tensor([[0] * 19 + [1], [2] * 20]), 4).float(), th.ones(2, 20))
    assert rare["active"] == 2.0  # role 1 on 1 of 40 agent-steps (< 5%), role 3 on none
    spread = role_liveness(th.eye(4).expand(3, -1, -1), th.ones(3, 4))
    assert spread["usage_entropy_share"] == pytest.approx(1.0) and spread["active"] == 4.0
    assert set(liveness(None, th.zeros(2, 4, dtype=th.long), roles, alive)) == {
        "roles/usage_entropy_share", "roles/active"}


def test_training_logs_the_diagnostics_and_a_run_folder_gives_them_back(tmp_path):
    pytest.importorskip("tensorboard")
    model = _small(tensorboard_log=str(tmp_path))
    model.learn(64, tb_log_name="tb")
    back = read_liveness(tmp_path)
    for key in ("order/entropy_share", "order/first_prob", "order/greedy_share", "roles/usage_entropy_share",
                "roles/active", "roles/score_0"):
        assert back[key].shape == (2, 2), key  # two rollouts: (env steps, value) rows
    assert list(back["order/first_prob"][:, 0]) == [32, 64]
    assert np.all((back["order/entropy_share"][:, 1] > 0) & (back["order/entropy_share"][:, 1] <= 1 + 1e-6))
    assert np.all((back["order/first_prob"][:, 1] >= 1 / 3 - 1e-6) & (back["order/first_prob"][:, 1] <= 1))
    assert np.all((back["order/greedy_share"][:, 1] >= 0) & (back["order/greedy_share"][:, 1] <= 1))
    kept = save_liveness(tmp_path, tmp_path / "kept")  # a results folder without the events
    assert kept == tmp_path / "kept" / "liveness.csv"
    again = read_liveness(kept.parent)
    assert set(again) == set(back)
    for key, values in back.items():
        np.testing.assert_allclose(again[key], values, rtol=1e-5)


def test_pmat_preset_has_pmats_scorer_and_starts_with_uniform_orders():
    """PMAT's scorer (LayerNorm, Linear-GELU-LayerNorm twice, Linear with gain 0.01): at the start
    the scores are nearly equal, so sampled orders are nearly uniform; the paper's RGCA with
    PyTorch's initialisation is not held to that."""
    model = _small("pmat", env_kind="continuous")
    policy = model.policy
    layers = [type(m).__name__ for m in policy.scorer.mlp]
    assert layers == ["LayerNorm", "Linear", "GELU", "LayerNorm", "Linear", "GELU", "LayerNorm", "Linear"]
    assert policy.score_form == "pmat"
    assert load_hyperparams("pmat", "ant8x1")["rank_coef"] == pytest.approx(1e-4)  # PMAT's ranking-loss weight
    obs = {k: th.as_tensor(v) for k, v in model.env.reset().items()}
    out = policy.act(obs)
    assert bool(((out.scores > 5.4) & (out.scores < 5.6)).all())  # 9 sigmoid(~0) + 1
    stats = order_liveness(policy.order_logits(out.scores), out.order)
    assert stats["entropy_share"] > 0.999 and stats["first_prob"] < 1 / 3 + 0.01
