"""The role and order losses against hand computations: Eq 5 (Gumbel-Softmax roles), Eq 6
(distinct roles), Eq 7 (temporal consistency) and Eq 13 (rank loss), and the rank loss's direction."""

from __future__ import annotations

import copy
import itertools
import math

import numpy as np
import pytest
import torch as th
from conftest import make_order_game
from dying_env import collect_rollout, make_dying_team
from scipy import stats
from stable_baselines3.common.vec_env import DummyVecEnv
from torch import nn

from sb3_rpmat import make_model
from sb3_rpmat.buffers import RPMATRolloutSamples
from sb3_rpmat.nn.role_encoder import RoleEncoder, RoleOutput

SMALL = dict(n_steps=14, batch_size=28, n_epochs=1, learning_rate=1e-3)
SMALL_POLICY = dict(n_embd=32, history_len=4)
LEARNED_ORDER = ["rpmat", "rpmat_window", "pmat", "rpmat_fix", "rpmat_random"]


def _model(preset: str, env_fn=make_dying_team, n_envs: int = 2, policy_kwargs=None, **kwargs):
    venv = DummyVecEnv([env_fn] * n_envs)
    return make_model(preset, venv, seed=0, policy_kwargs={**SMALL_POLICY, **(policy_kwargs or {})},
                      **{**SMALL, **kwargs})


def _kl(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """KL(p || q) over the last axis, by the definition."""
    return (p * (np.log(p) - np.log(q))).sum(-1)


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


# ------------------------------------------------------------------------------------- Eq 6
def test_distinct_loss_eq6_by_hand():
    """L_distinct = -1/(d(d-1)) sum_{j != l} ||z_j - z_l||^2 over the L2-normalised prototypes (README)."""
    encoder = RoleEncoder(obs_dim=2, n_roles=3, hidden=2)
    encoder.prototype_mlp = nn.Identity()  # the prototypes are then the (normalised) seeds
    with th.no_grad():
        encoder.prototype_seed.copy_(th.tensor([[3.0, 4.0], [1.0, 0.0], [0.0, -2.0]]))
    # unit prototypes (0.6, 0.8), (1, 0), (0, -1): squared distances 0.8, 3.6, 2.0, each pair counted twice
    expected = -(2 * (0.8 + 3.6 + 2.0)) / (3 * 2)
    assert encoder.distinct_loss("paper").item() == pytest.approx(expected, abs=1e-6)
    with th.no_grad():
        encoder.prototype_seed.mul_(10.0)  # normalised: the scale of the prototypes does not matter
    assert encoder.distinct_loss("paper").item() == pytest.approx(expected, abs=1e-6)

    two = RoleEncoder(obs_dim=2, n_roles=2, hidden=2)
    two.prototype_mlp = nn.Identity()
    with th.no_grad():
        two.prototype_seed.copy_(th.tensor([[0.0, 5.0], [0.0, -0.1]]))
    assert two.distinct_loss("paper").item() == pytest.approx(-4.0, abs=1e-6)  # antipodal: the bound of unit vectors
    with th.no_grad():
        two.prototype_seed.copy_(th.tensor([[1.0, 1.0], [2.0, 2.0]]))
    assert two.distinct_loss("paper").item() == pytest.approx(0.0, abs=1e-6)  # the same direction: no separation


def test_distinct_loss_eq6_of_the_learned_prototypes():
    """With the prototype MLP in place: the same formula on its normalised outputs, loops in float64."""
    th.manual_seed(0)
    encoder = RoleEncoder(obs_dim=5, n_roles=4, hidden=8)
    with th.no_grad():
        encoder.prototype_seed.normal_(0.0, 3.0)
        raw = encoder.prototype_mlp(encoder.prototype_seed).double().numpy()
    unit = raw / np.linalg.norm(raw, axis=1, keepdims=True)
    d = len(unit)
    total = sum(float(((unit[j] - unit[l]) ** 2).sum()) for j, l in itertools.permutations(range(d), 2))
    assert encoder.distinct_loss("paper").item() == pytest.approx(-total / (d * (d - 1)), abs=1e-5)


# ------------------------------------------------------------------------------------- Eq 7
def test_consistency_loss_eq7_by_hand():
    """L_consist = 1/N sum_k KL(P_{t-1} || P_t), averaged over the samples that have a step t-1."""
    logits = th.tensor([[[2.0, 0.0, -1.0], [0.5, 0.5, 0.0]],
                        [[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]],
                        [[-1.0, 0.0, 4.0], [3.0, -2.0, 0.0]]])  # (batch 3, N = 2 agents, d = 3 roles)
    prev = th.tensor([[[0.0, 1.0, 0.0], [0.5, -1.0, 2.0]],
                      [[9.0, 0.0, 0.0], [0.0, 5.0, 0.0]],
                      [[0.0, 0.0, 0.0], [1.0, 1.0, -1.0]]])
    length = th.tensor([2, 1, 5])  # the second sample is an episode's first step: no t-1
    p_now, p_prev = _softmax(logits.double().numpy()), _softmax(prev.double().numpy())
    per_sample = _kl(p_prev, p_now).mean(-1)  # (batch,), mean over the N agents
    expected = (per_sample[0] + per_sample[2]) / 2
    got = float(RoleEncoder.consistency_loss(RoleOutput(logits, prev, length)))
    assert got == pytest.approx(expected, rel=1e-5)
    reverse = (_kl(p_now, p_prev).mean(-1)[[0, 2]]).mean()
    assert abs(reverse - expected) > 0.05  # the direction KL(P_{t-1} || P_t) is what was checked
    assert float(RoleEncoder.consistency_loss(RoleOutput(logits, logits.clone(), length))) == pytest.approx(0, abs=1e-7)
    assert float(RoleEncoder.consistency_loss(RoleOutput(logits, prev, th.ones(3, dtype=th.long)))) == 0.0


WINDOW_LONGER_THAN_EPISODE = (4, 4)  # (history_len, episode_length)
EPISODE_LONGER_THAN_WINDOW = (3, 6)
WINDOW_DISCREPANCY = pytest.mark.xfail(strict=True, reason=(
    "discrepancy: once an episode is longer than the window, the window memory's P_{t-1} is the GRU "
    "output at the window's second-to-last position (H - 1 observations), not the role distribution "
    "the policy had at step t-1 (H observations)"))


@pytest.mark.parametrize("memory, sizes", [
    pytest.param("window", WINDOW_LONGER_THAN_EPISODE, id="window-episode_in_window"),
    pytest.param("window", EPISODE_LONGER_THAN_WINDOW, id="window-episode_longer", marks=WINDOW_DISCREPANCY),
    pytest.param("recurrent", WINDOW_LONGER_THAN_EPISODE, id="recurrent-episode_in_window"),
    pytest.param("recurrent", EPISODE_LONGER_THAN_WINDOW, id="recurrent-episode_longer"),
])
def test_consistency_loss_compares_consecutive_steps_role_distributions(memory, sizes):
    """Eq 7 on a rollout: KL between the role distributions the policy had at steps t-1 and t.

    The role distribution at a step is recomputed from the stored observations alone: the role
    encoder over that step's memory (window: the episode's last ``history_len`` observations;
    recurrent: the whole episode so far). Role-encoder weights are drawn at a scale that gives
    role logits of order 1, so the KL is not float noise whatever the initialisation.
    """
    history_len, episode_length = sizes
    preset = "rpmat_window" if memory == "window" else "rpmat"
    model = _model(preset, lambda: make_order_game(episode_length=episode_length), n_steps=12, batch_size=24,
                   policy_kwargs=dict(history_len=history_len))
    assert model.policy.role_memory == memory
    encoder = model.policy.role_encoder
    th.manual_seed(1)
    with th.no_grad():
        for p in encoder.parameters():
            p.normal_(0.0, 0.5)
    buf = collect_rollout(model)
    obs, starts = buf.observations["obs"].copy(), buf.episode_starts.copy()  # (T, E, n, d), (T, E)
    T, E = starts.shape

    def role_distribution(e: int, t: int) -> np.ndarray:  # (n, n_roles) at step t of env e
        episode_start = max(u for u in range(t + 1) if starts[u, e])
        first = episode_start if memory == "recurrent" else max(episode_start, t - history_len + 1)
        steps = th.as_tensor(obs[first : t + 1, e]).unsqueeze(0)  # (1, length, n, d), newest last
        with th.no_grad():
            logits = encoder(steps, th.tensor([steps.shape[1]])).logits[0]
        return _softmax(logits.double().numpy())

    assert starts[0].all()  # every env starts an episode at the rollout's first step
    kls = [_kl(role_distribution(e, t - 1), role_distribution(e, t)).mean()
           for e in range(E) for t in range(1, T) if not starts[t, e]]
    expected = float(np.mean(kls))
    assert expected > 1e-3
    with th.no_grad():
        got = float(model.compute_losses(next(buf.get(T * E)), 0.2, None, 0.2)["consist_loss"])
    assert got == pytest.approx(expected, rel=1e-4)


# ------------------------------------------------------------------------------------- Eq 13
def _plackett_luce_log_prob(logits: np.ndarray, order: np.ndarray, alive: np.ndarray | None = None) -> float:
    """Eq 11 as a product over positions: exp(s_{sigma(k)}) / sum_{m >= k} exp(s_{sigma(m)}), over
    the living agents only (the dead act after them, with no factor)."""
    living = [i for i in order if alive is None or alive[i] > 0]
    total = 0.0
    for k in range(len(living)):
        rest = logits[living[k:]]
        total += logits[living[k]] - math.log(np.exp(rest).sum())
    return total


@pytest.mark.parametrize("preset", LEARNED_ORDER)
def test_rank_loss_eq13_by_hand(preset):
    """L_Rank = -1/T sum_t min(r_t A_sigma, clip(r_t, 1 +- eps) A_sigma), on a constructed minibatch.

    r_t is the ratio of the stored order's Plackett-Luce probabilities (new over stored), set here
    to chosen values inside and outside the clip range; A_sigma is the team advantage, the mean of
    the per-agent advantages of the agents alive at that step (dead agents hold 1000, which must
    not count). The clip range of the rank loss (0.25) differs from the action clip range (0.1).
    """
    model = _model(preset, policy_kwargs=dict(score_scale=3.0))
    policy = model.policy
    buf = collect_rollout(model)
    batch = next(buf.get(buf.buffer_size * buf.n_envs))
    size = batch.orders.shape[0]
    with th.no_grad():
        ev = policy.evaluate(batch.observations, batch.actions, batch.orders, batch.role_memory,
                             role_noise=batch.role_noise)
    scores = ev.scores.double().numpy()  # Eq 11's weights: exp(3 S), or S ** 3 with PMAT's form
    logits = 3.0 * (np.log(scores) if policy.score_form == "pmat" else scores)
    orders = batch.orders.numpy()
    alive = batch.observations["alive"].numpy()
    new_log_prob = np.array([_plackett_luce_log_prob(logits[i], orders[i], alive[i]) for i in range(size)])
    np.testing.assert_allclose(ev.order_log_prob.double().numpy(), new_log_prob, atol=1e-5)

    ratio = np.resize([0.5, 0.9, 1.0, 1.2, 1.6, 0.7, 1.3, 0.95, 0.76, 1.1], size)
    assert (alive == 0).any() and (alive.sum(-1) >= 1).all()
    rng = np.random.default_rng(0)
    advantages = np.where(alive > 0, rng.normal(0.0, 1.0, alive.shape), 1000.0)
    team = (advantages * alive).sum(-1) / alive.sum(-1)
    clipped = np.clip(ratio, 0.75, 1.25)
    expected = -np.minimum(ratio * team, clipped * team).mean()
    assert ((ratio * team > clipped * team) & (ratio != clipped)).any()  # some rows take the clipped term
    assert ((ratio * team < clipped * team) & (ratio != clipped)).any()  # and some the unclipped one

    constructed = batch._replace(
        old_order_log_probs=th.as_tensor(new_log_prob - np.log(ratio), dtype=th.float32),
        agent_advantages=th.as_tensor(advantages, dtype=th.float32),
    )
    with th.no_grad():
        losses = model.compute_losses(constructed, 0.1, None, 0.25)
    assert float(losses["rank_loss"]) == pytest.approx(expected, rel=1e-4, abs=1e-5)
    assert float(losses["order_clip_fraction"]) == pytest.approx(np.mean(np.abs(ratio - 1) > 0.25), abs=1e-6)


@pytest.mark.parametrize("preset", ["rpmat", "pmat"])
def test_rank_advantage_centred_over_the_rollout(preset):
    """With dead agents the steps' team advantages (alive means of advantages normalised over alive
    agent-steps) do not average to 0; ``rank_advantage="centred"`` (the default) subtracts their
    rollout mean, so a shift of every advantage leaves the rank loss as it is, while ``"raw"`` keeps
    Eq 13's team advantage (baseline 0)."""
    model = _model(preset, policy_kwargs=dict(score_scale=3.0))
    assert model.rank_advantage == "centred"
    buf = collect_rollout(model)
    alive = buf.observations["alive"]
    assert (alive.sum(-1) < alive.shape[-1]).any()  # steps with agents gone
    buf.normalize_advantages()
    team = (buf.agent_advantages * alive).sum(-1) / np.maximum(alive.sum(-1), 1)
    baseline = model.rank_baseline(buf)
    assert baseline == pytest.approx(team[alive.sum(-1) > 0].mean(), abs=1e-6)
    assert abs(baseline) > 1e-3  # the uncentred mean is not 0 here
    assert abs((team - baseline)[alive.sum(-1) > 0].mean()) < 1e-6

    batch = next(buf.get(buf.buffer_size * buf.n_envs))
    shifted = batch._replace(agent_advantages=batch.agent_advantages + 0.7 * batch.observations["alive"])
    with th.no_grad():
        centred = float(model.compute_losses(batch, 0.2, None, 0.2, rank_baseline=baseline)["rank_loss"])
        again = float(model.compute_losses(shifted, 0.2, None, 0.2, rank_baseline=baseline + 0.7)["rank_loss"])
        uncentred = float(model.compute_losses(batch, 0.2, None, 0.2)["rank_loss"])
    assert centred == pytest.approx(again, abs=1e-5)
    # at ratio 1 the rank loss is minus the mean advantage: about 0 centred, minus the baseline raw
    assert centred == pytest.approx(0.0, abs=1e-5) and uncentred == pytest.approx(-baseline, rel=1e-3, abs=1e-5)
    model.rank_advantage = "raw"
    assert model.rank_baseline(buf) == 0.0
    full = _model(preset, make_order_game)  # nobody leaves: the mean is 0 already, nothing is subtracted
    full_buf = collect_rollout(full)
    full_buf.normalize_advantages()
    assert (full_buf.observations["alive"] == 1).all() and full.rank_baseline(full_buf) == 0.0
    with pytest.raises(ValueError, match="rank_advantage"):
        _model(preset, rank_advantage="mean")


def _rows(batch: RPMATRolloutSamples, rows: slice) -> RPMATRolloutSamples:
    """The minibatch made of some rows of ``batch``."""
    return RPMATRolloutSamples(*[
        None if field is None else {k: v[rows] for k, v in field.items()} if isinstance(field, dict) else field[rows]
        for field in batch
    ])


def _order_log_prob(policy, batch: RPMATRolloutSamples) -> th.Tensor:
    return policy.evaluate(batch.observations, batch.actions, batch.orders, batch.role_memory,
                           role_noise=batch.role_noise).order_log_prob.detach()


def _rank_step(model, batch: RPMATRolloutSamples) -> th.Tensor:
    """Change of the stored orders' log-probs after one Adam step on L_Rank alone; the weights are restored."""
    policy = model.policy
    saved = copy.deepcopy(policy.state_dict())
    optimizer = th.optim.Adam(policy.parameters(), lr=1e-3)
    before = _order_log_prob(policy, batch)
    loss = model.compute_losses(batch, 0.2, None, 0.2)["rank_loss"]
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    change = _order_log_prob(policy, batch) - before
    policy.load_state_dict(saved)
    return change


@pytest.mark.parametrize("preset", ["rpmat", "pmat"])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_rank_loss_step_moves_the_stored_orders_probability_with_the_advantage(preset, sign):
    """One optimizer step on L_Rank with a positive team advantage makes the stored order more
    likely (the paper's feedback loop), with a negative one less likely: for a one-step minibatch,
    and on average over a whole rollout's (orders that share weights can pull against each other)."""
    model = _model(preset, policy_kwargs=dict(score_scale=3.0))
    buf = collect_rollout(model)
    batch = next(buf.get(buf.buffer_size * buf.n_envs))
    batch = batch._replace(agent_advantages=th.full_like(batch.agent_advantages, sign))
    np.testing.assert_allclose(_order_log_prob(model.policy, batch).numpy(), batch.old_order_log_probs.numpy(),
                               atol=1e-5)  # the ratio starts at 1: inside the clip range
    choices = (batch.observations["alive"] > 0.5).sum(-1) >= 2  # a lone living agent's order is no choice
    for row in th.nonzero(choices).flatten()[:4].tolist():
        change = _rank_step(model, _rows(batch, slice(row, row + 1)))
        assert sign * float(change[0]) > 0, row
    assert sign * float(_rank_step(model, batch).mean()) > 0


def _grad_size(module: nn.Module) -> float:
    """Sum of the absolute gradients of a module's parameters (0 where none arrived)."""
    return sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)


@pytest.mark.parametrize("preset", ["rpmat", "pmat"])
def test_encoder_rank_grad_decides_whether_the_rank_loss_trains_the_encoder(preset):
    """``encoder_rank_grad=False``: L_Rank's gradient reaches the scorer (and the role encoder)
    but not the shared encoder; ``True``: the encoder too. The loss itself is the same number."""
    grads, losses = {}, {}
    for flag in (True, False):
        model = _model(preset, policy_kwargs=dict(score_scale=3.0, encoder_rank_grad=flag))
        buf = collect_rollout(model)
        batch = next(buf.get(buf.buffer_size * buf.n_envs))
        batch = batch._replace(agent_advantages=th.randn_like(batch.agent_advantages))
        model.policy.zero_grad()
        loss = model.compute_losses(batch, 0.2, None, 0.2)["rank_loss"]
        loss.backward()
        losses[flag] = loss.item()
        grads[flag] = {"encoder": _grad_size(model.policy.encoder), "scorer": _grad_size(model.policy.scorer)}
        if preset == "rpmat":
            grads[flag]["roles"] = _grad_size(model.policy.role_encoder)
    assert losses[True] == pytest.approx(losses[False], rel=1e-6)
    assert grads[True]["encoder"] > 0 and grads[False]["encoder"] == 0.0
    for part in grads[False]:
        if part != "encoder":
            assert grads[False][part] > 0 and grads[False][part] == pytest.approx(grads[True][part], rel=1e-5)


# ------------------------------------------------------------------------------------- Eq 5
@pytest.mark.parametrize("tau", [0.5, 1.0, 2.0])
def test_gumbel_softmax_role_sampling_frequencies(tau):
    """g = softmax((L + G) / tau), G standard Gumbel (Eq 5): argmax g ~ softmax(L) for any tau.

    The role encoder is made to output fixed logits L, so the policy's own sampling path
    (act without a history, sampled; and greedy) is what is measured.
    """
    model = _model("rpmat", make_order_game, n_envs=1, batch_size=14, policy_kwargs=dict(gumbel_tau=tau))
    policy = model.policy
    fixed = th.tensor([[2.0, 0.0, -1.0, 0.5], [0.0, 0.0, 0.0, 0.0], [-1.0, 1.0, 3.0, -2.0]])  # (n = 3, roles)

    def fixed_logits(history, length, h0=None):
        logits = fixed.expand(history.shape[0], -1, -1)
        return RoleOutput(logits, logits, length)

    policy.role_encoder.forward = fixed_logits
    obs, _ = make_order_game().reset(seed=0)
    draws = 20_000
    batch = {k: th.as_tensor(v).unsqueeze(0).expand(draws, *v.shape).contiguous() for k, v in obs.items()}
    th.manual_seed(0)
    out = policy.act(batch)
    noise, roles = out.role_noise, out.roles  # (draws, n, n_roles)
    th.testing.assert_close(roles, th.softmax((fixed + noise) / tau, dim=-1), atol=1e-6, rtol=0)
    assert stats.kstest(noise.flatten()[:20_000].numpy(), "gumbel_r").pvalue > 1e-3  # standard Gumbel
    target = th.softmax(fixed, dim=-1).double().numpy()
    for agent in range(3):
        counts = np.bincount(roles[:, agent].argmax(-1).numpy(), minlength=4)
        expected = target[agent] / target[agent].sum() * counts.sum()
        assert stats.chisquare(counts, expected).pvalue > 1e-3, (agent, counts)
    greedy = policy.act({k: v[:2] for k, v in batch.items()}, deterministic=True)
    assert greedy.role_noise is None
    th.testing.assert_close(greedy.roles[0], th.softmax(fixed / tau, dim=-1), atol=1e-6, rtol=0)
