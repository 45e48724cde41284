"""Whether the order can carry information: tokens that say who acted, dead agents out of the
order, an order form that can leave uniform, roles that noise cannot fake, the order's own
learning rate."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch as th
from conftest import TRANSFORMER_PRESETS, make_order_game
from dying_env import collect_rollout, make_dying_team
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_rpmat import RPMAT, make_model
from sb3_rpmat.common.liveness import order_liveness, role_liveness
from sb3_rpmat.nn.decoder import OrderedDecoder
from sb3_rpmat.nn.recompute import generate_recomputed
from sb3_rpmat.nn.role_encoder import role_information
from sb3_rpmat.plackett_luce import PlackettLuce, min_entropy_share

pytestmark = pytest.mark.usefixtures("first_minibatch_measured")  # the tests read first_minibatch_deviation

SMALL = dict(n_steps=8, batch_size=16, n_epochs=1, learning_rate=1e-3)


# --- 1. tokens that say who acted -------------------------------------------------------------
def _swap_case(decoder: OrderedDecoder, ident: th.Tensor | None) -> tuple[th.Tensor, th.Tensor]:
    """Agent 2's log-probability in "agent 0 takes 2, agent 1 takes 4, order 0->1->2" and in
    "agent 1 takes 2, agent 0 takes 4, order 1->0->2" (agent 2's own action the same)."""
    th.manual_seed(0)
    o_hat = th.randn(1, 3, 16)
    first = decoder.evaluate(o_hat, th.tensor([[0, 1, 2]]), th.tensor([[2, 4, 1]]), None, ident)[0]
    second = decoder.evaluate(o_hat, th.tensor([[1, 0, 2]]), th.tensor([[4, 2, 1]]), None, ident)[0]
    return first[0, 2], second[0, 2]


def test_action_tokens_cannot_tell_whose_action_it_was():
    """MAT's token: the swapped joint action gives agent 2 the same input, whatever the weights."""
    th.manual_seed(1)
    decoder = OrderedDecoder(5, True, n_embd=16)
    a, b = _swap_case(decoder, None)
    assert th.allclose(a, b, atol=1e-6)


def test_who_tokens_tell_whose_action_it_was():
    th.manual_seed(1)
    decoder = OrderedDecoder(5, True, n_embd=16, who_dim=16)
    th.manual_seed(0)
    ident = th.randn(1, 3, 16)  # the policy passes o_hat here
    a, b = _swap_case(decoder, ident)
    assert not th.allclose(a, b, atol=1e-4)


@pytest.mark.parametrize("discrete", [True, False])
@pytest.mark.parametrize("n_head,n_block", [(1, 1), (2, 2)])
def test_who_tokens_cached_equals_recompute_and_teacher_forced(discrete, n_head, n_block):
    th.manual_seed(3)
    decoder = OrderedDecoder(3, discrete, n_embd=32, n_head=n_head, n_block=n_block, who_dim=40)
    batch, n = 6, 5
    o_hat, ident = th.randn(batch, n, 32), th.randn(batch, n, 40)
    order = th.stack([th.randperm(n) for _ in range(batch)])
    th.manual_seed(7)
    cached = decoder.generate(o_hat, order, None, ident=ident)
    th.manual_seed(7)
    full = generate_recomputed(decoder, o_hat, order, None, ident=ident)
    assert th.allclose(cached.actions.float(), full.actions.float(), atol=1e-5)
    assert th.allclose(cached.log_prob, full.log_prob, atol=1e-5)
    teacher, _ = decoder.evaluate(o_hat, order, cached.actions, None, ident)
    assert th.allclose(teacher, cached.log_prob, atol=1e-5)
    # the identities matter: other identities, other log-probabilities of the same actions
    other, _ = decoder.evaluate(o_hat, order, cached.actions, None, ident.flip(1))
    assert not th.allclose(other, teacher, atol=1e-4)


@pytest.mark.parametrize("preset", TRANSFORMER_PRESETS)
def test_every_preset_replays_its_rollout_with_its_tokens(preset):
    """Acting (cached decoding) and training (teacher-forced) compute the same log-probabilities."""
    model = make_model(preset, DummyVecEnv([make_order_game] * 2), seed=0, policy_kwargs=dict(n_embd=16),
                       **SMALL)
    expected = {"mat": 0}.get(preset)
    if expected is not None:
        assert model.policy.who_dim == expected
    else:
        assert model.policy.who_dim >= model.policy.n_embd  # every preset whose order is not fixed
    model.learn(16)
    assert max(model.first_minibatch_deviation.values()) <= 1e-5


def test_action_token_checkpoint_refuses_in_one_line(tmp_path):
    venv = DummyVecEnv([make_order_game])
    old = make_model("rpmat", venv, seed=0, policy_kwargs=dict(n_embd=16, tokens="action"), **SMALL)
    state = old.policy.state_dict()
    new = make_model("rpmat", venv, seed=0, policy_kwargs=dict(n_embd=16), **SMALL)
    with pytest.raises(ValueError, match="action-only tokens") as info:
        new.policy.load_state_dict(state)
    assert "\n" not in str(info.value)
    # saved with its tokens named, it loads as it was
    old.save(tmp_path / "old.zip")
    loaded = RPMAT.load(tmp_path / "old.zip", env=venv)
    assert loaded.policy.tokens == "action" and loaded.policy.decoder.who_embed is None


# --- 2. dead agents out of the order ----------------------------------------------------------
def test_plackett_luce_orders_the_living_first_and_gives_the_dead_no_factor():
    th.manual_seed(0)
    logits = th.randn(4, 5, requires_grad=True)
    valid = th.tensor([[1, 1, 1, 1, 1], [1, 0, 1, 0, 1], [0, 0, 1, 0, 0], [0, 0, 0, 0, 0]], dtype=th.bool)
    dist = PlackettLuce(logits, valid)
    for _ in range(20):
        order = dist.sample()
        placed = valid.gather(1, order)
        assert (placed[:, :-1] >= placed[:, 1:]).all()  # the living first
        for row in range(4):
            dead = order[row][~placed[row]]
            assert (dead[:-1] < dead[1:]).all()  # the dead in index order
    # the distribution sums to one over the orders that can occur, and its entropy is over the living
    assert th.allclose(dist.exact_entropy()[2:], th.zeros(2), atol=1e-6)
    living_only = PlackettLuce(logits[1:2, [0, 2, 4]])
    assert th.allclose(dist.exact_entropy()[1], living_only.exact_entropy()[0], atol=1e-5)
    order = dist.sample()
    assert th.allclose(dist.log_prob(order)[2:], th.zeros(2))
    # a dead agent's score gets no gradient from the order's log-probability or entropy
    (dist.log_prob(order).sum() + dist.chain_entropy(order).sum()).backward()
    assert logits.grad is not None
    assert (logits.grad[~valid] == 0).all()
    assert (logits.grad[valid].abs() > 0).any()


def test_dead_agents_act_last_in_a_real_rollout_and_leave_the_order_loss():
    model = make_model("rpmat", DummyVecEnv([lambda: make_dying_team(lifetimes=(4, 2, 1, 3))] * 2), seed=0,
                       policy_kwargs=dict(n_embd=16), **SMALL)
    buffer = collect_rollout(model)
    alive = th.as_tensor(buffer.observations["alive"]).reshape(-1, 4) > 0.5
    orders = th.as_tensor(buffer.orders).reshape(-1, 4).long()
    assert (~alive).any() and alive.any(-1).all()
    placed = alive.gather(1, orders)
    assert (placed[:, :-1] >= placed[:, 1:]).all()  # never a dead agent before a living one
    # the stored order log-probabilities count only the living's places: one agent left, no choice
    one_left = alive.sum(-1) == 1
    stored = th.as_tensor(buffer.order_log_probs).reshape(-1)
    assert one_left.any() and th.allclose(stored[one_left], th.zeros(int(one_left.sum())), atol=1e-6)
    assert (stored[alive.sum(-1) >= 2] < 0).all()


def test_rgca_ignores_dead_agents_observations():
    model = make_model("rpmat", DummyVecEnv([lambda: make_dying_team(lifetimes=(4, 2, 1))]), seed=0,
                       policy_kwargs=dict(n_embd=16), **SMALL)
    scorer = model.policy.scorer
    th.manual_seed(0)
    roles, o_hat = th.softmax(th.randn(2, 3, 4), -1), th.randn(2, 3, 16)
    alive = th.tensor([[1.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    changed = o_hat.clone()
    changed[0, 2], changed[1, 1:] = 5.0, -3.0  # only dead agents' features change
    before, after = scorer(roles, o_hat, alive), scorer(roles, changed, alive)
    living = alive > 0.5
    assert th.allclose(before[living], after[living], atol=1e-6)
    assert not th.allclose(scorer(roles, o_hat), scorer(roles, changed), atol=1e-4)


@pytest.mark.smax
def test_smax_rollout_with_dead_agents_orders_the_living_first():
    pytest.importorskip("jaxmarl")
    from envs.smax_vec import SMAXVecEnv

    venv = SMAXVecEnv("smax_3m", 2, max_steps=60)
    model = make_model("rpmat", venv, env_name="smax_3m", seed=0, policy_kwargs=dict(n_embd=16),
                       n_steps=60, batch_size=60, n_epochs=1)
    buffer = collect_rollout(model)
    alive = th.as_tensor(buffer.observations["alive"]).reshape(-1, 3) > 0.5
    orders = th.as_tensor(buffer.orders).reshape(-1, 3).long()
    if not (~alive).any():
        pytest.skip("no agent died in this rollout")
    placed = alive.gather(1, orders)
    assert (placed[:, :-1] >= placed[:, 1:]).all()


# --- 3. an order that can leave uniform ---------------------------------------------------------
def test_bounded_scores_cap_the_order_near_uniform_and_logits_do_not():
    n = 4
    paper = min_entropy_share(n, 0.0, 1.0, restarts=4, steps=150)  # the paper's sigmoid scores
    wider = min_entropy_share(n, 0.0, 5.0, restarts=4, steps=150)
    assert paper > 0.85 and 0.0 < wider < paper
    assert min_entropy_share(n, 0.0, float("inf")) == 0.0
    sharp = PlackettLuce(th.tensor([[60.0, 40.0, 20.0, 0.0]]))  # unbounded logits reach a point mass
    assert float(sharp.exact_entropy()[0]) < 1e-5


def test_order_entropy_coefficient_follows_its_target():
    model = make_model("rpmat", DummyVecEnv([make_order_game]), seed=0, policy_kwargs=dict(n_embd=16),
                       order_entropy_target=0.5, **SMALL)
    start = model.order_ent_coef
    model._adapt_order_ent_coef(0.2)  # orders sharper than the target: more bonus
    assert model.order_ent_coef > start
    raised = model.order_ent_coef
    model._adapt_order_ent_coef(0.9)
    assert model.order_ent_coef < raised
    with pytest.raises(ValueError, match="order_entropy_target"):
        make_model("rpmat", DummyVecEnv([make_order_game]), order_entropy_target=1.5)


# --- 4. roles that noise cannot fake -----------------------------------------------------------
def test_role_information_is_zero_for_roles_only_noise_tells_apart():
    logits = th.zeros(64, 3, 4)
    assert float(role_information(logits)) == pytest.approx(0.0, abs=1e-6)
    # pure-noise roles pass the usage diagnostics on the Gumbel-perturbed vectors ...
    th.manual_seed(0)
    noisy = th.softmax(logits - th.log(-th.log(th.rand_like(logits))), -1)
    alive = th.ones(64, 3)
    out = role_liveness(noisy, alive, probs=th.softmax(logits, -1))
    assert out["usage_entropy_share"] > 0.95 and out["active"] == 4
    # ... and fail the noise-free ones
    assert out["info_share"] == pytest.approx(0.0, abs=1e-6)
    assert out["purity"] == pytest.approx(0.25, abs=1e-6)


def test_role_information_is_log_d_for_distinct_certain_balanced_roles():
    d = 4
    logits = (th.eye(d) * 50).repeat(8, 1).view(8, d, d)  # agent i always holds role i
    assert float(role_information(logits)) == pytest.approx(math.log(d), rel=1e-4)
    out = role_liveness(th.softmax(logits, -1), th.ones(8, d), probs=th.softmax(logits, -1))
    assert out["info_share"] == pytest.approx(1.0, rel=1e-4) and out["purity"] == pytest.approx(1.0, rel=1e-4)


def test_role_info_bonus_raises_role_information():
    venv = DummyVecEnv([make_order_game] * 2)
    kwargs = dict(seed=0, policy_kwargs=dict(n_embd=16), n_steps=16, batch_size=32, n_epochs=4,
                  learning_rate=3e-3, rank_coef=0.0)
    infos = {}
    for coef in (0.0, 1.0):
        model = make_model("rpmat", venv, role_info_coef=coef, **kwargs)
        model.learn(160)
        buffer = model.rollout_buffer
        agent_obs = th.as_tensor(buffer.observations["obs"])
        agent_obs = agent_obs.reshape(-1, *agent_obs.shape[-2:])  # (N, n, obs_dim)
        role = model.policy.role_encoder(agent_obs.unsqueeze(1), th.ones(len(agent_obs), dtype=th.long))
        infos[coef] = float(role_information(role.logits))
    assert infos[1.0] > infos[0.0] + 0.05


def test_order_liveness_counts_only_the_living():
    logits = th.tensor([[5.0, 0.0, 0.0]] * 4)
    order = th.tensor([[0, 1, 2]] * 4)
    alive = th.tensor([[1.0, 1.0, 0.0]] * 4)
    out = order_liveness(logits, order, alive)
    assert out["first_prob"] == pytest.approx(1 / (1 + math.exp(-5.0)), rel=1e-5)
    two = PlackettLuce(logits[:, :2].double())
    assert out["entropy_share"] == pytest.approx(float(two.exact_entropy()[0]) / math.log(2), rel=1e-5)


# --- 5. the order's own learning rate -----------------------------------------------------------
def test_scorer_and_role_encoder_have_their_own_learning_rate():
    model = make_model("rpmat", DummyVecEnv([make_order_game]), seed=0,
                       policy_kwargs=dict(n_embd=16, order_lr_scale=10.0), **SMALL)
    groups = model.policy.optimizer.param_groups
    assert len(groups) == 2
    order_params = {id(p) for m in (model.policy.scorer, model.policy.role_encoder) for p in m.parameters()}
    assert {id(p) for p in groups[1]["params"]} == order_params
    model.set_logger(configure(None, [""]))
    model._update_learning_rate(model.policy.optimizer)
    assert groups[1]["lr"] == pytest.approx(10.0 * groups[0]["lr"])
    model.learn(16)
    assert groups[1]["lr"] == pytest.approx(10.0 * groups[0]["lr"])
    same = make_model("rpmat", DummyVecEnv([make_order_game]), seed=0, policy_kwargs=dict(n_embd=16), **SMALL)
    assert len(same.policy.optimizer.param_groups) == 1  # scale 1: one group, one fused Adam step
    assert {id(p) for p in same.policy.optimizer.param_groups[0]["params"]} == {id(p) for p in same.policy.parameters()}
    mat = make_model("mat", DummyVecEnv([make_order_game]), seed=0, policy_kwargs=dict(n_embd=16), **SMALL)
    assert len(mat.policy.optimizer.param_groups) == 1
    assert np.isclose(mat.policy.optimizer.param_groups[0]["lr"], 1e-3)


def test_a_leader_only_rank_loss_sees_the_first_place_alone():
    """``rank_places=1``: the stored and replayed order log-probability is the first place's, the
    rollout replays exactly, and the rank loss's gradient on the order logits moves nothing but
    the first place's softmax (the later places get none)."""
    venv = DummyVecEnv([make_order_game] * 2)
    model = make_model("rpmat", venv, seed=0, policy_kwargs=dict(n_embd=16, rank_places=1), **SMALL)
    model.learn(16)
    assert max(model.first_minibatch_deviation.values()) <= 1e-5
    policy = model.policy
    batch = next(model.rollout_buffer.get(16))
    with th.no_grad():
        ev = policy.evaluate(batch.observations, batch.actions, batch.orders, batch.role_memory,
                             role_noise=batch.role_noise)
    first_place = th.log_softmax(policy.order_logits(ev.scores), -1).gather(-1, batch.orders[:, :1])[:, 0]
    assert th.allclose(ev.order_log_prob, first_place, atol=1e-5)
    logits = th.randn(5, 4, requires_grad=True)
    order = PlackettLuce(logits.detach()).sample()
    head = PlackettLuce(logits).log_prob(order, policy.rank_places)
    (grad,) = th.autograd.grad(head.sum(), logits)
    first = th.softmax(logits.detach(), -1)
    expected = -first
    expected[th.arange(5), order[:, 0]] += 1.0  # d log softmax(s)[first] / ds
    assert th.allclose(grad, expected, atol=1e-6)
    # the whole order's log-probability differs: later places add their factors
    assert not th.allclose(head, PlackettLuce(logits).log_prob(order))
    with pytest.raises(ValueError, match="rank_places"):
        make_model("rpmat", venv, seed=0, policy_kwargs=dict(n_embd=16, rank_places=0), **SMALL)
