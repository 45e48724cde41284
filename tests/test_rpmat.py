"""RPMAT policy + algorithm: rollout/training consistency, causality, KV cache, equivariance,
gradient paths, save/load, determinism and per-agent GAE."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest
import torch as th
from conftest import TEST_ENVS, TRANSFORMER_PRESETS, make_order_game
from dying_env import StepRecorder, collect_rollout, make_dying_team
from stable_baselines3 import PPO
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_rpmat import RPMAT, make_model
from sb3_rpmat.nn.decoder import OrderedDecoder, from_order, to_order
from sb3_rpmat.nn.recompute import generate_recomputed
from sb3_rpmat.nn.role_encoder import RoleEncoder
from sb3_rpmat.role_memory import WindowBatch

pytestmark = pytest.mark.usefixtures("first_minibatch_measured")  # the tests read first_minibatch_deviation

SMALL = dict(n_steps=16, batch_size=32, n_epochs=2, learning_rate=1e-3)
SMALL_POLICY = dict(n_embd=32, history_len=4)


def small_model(preset: str, env_kind: str = "discrete", seed: int = 0, n_envs: int = 2, **kwargs) -> RPMAT:
    venv = DummyVecEnv([TEST_ENVS[env_kind]] * n_envs)
    policy_kwargs = {**SMALL_POLICY, **kwargs.pop("policy_kwargs", {})}
    return make_model(preset, venv, seed=seed, policy_kwargs=policy_kwargs, **{**SMALL, **kwargs})


@pytest.mark.parametrize("env_kind", ["discrete", "continuous"])
@pytest.mark.parametrize("preset", TRANSFORMER_PRESETS)
def test_first_minibatch_ratios_are_one(preset, env_kind):
    """Rollout and training compute the same log-probs, order log-probs and values."""
    model = small_model(preset, env_kind, n_epochs=1, batch_size=32)
    model.learn(32)
    dev = model.first_minibatch_deviation
    assert set(dev) == {"action_ratio", "order_ratio", "value"}
    assert max(dev.values()) <= 1e-5, dev


def test_consistency_check_detects_a_wrong_order():
    """The ratio check is not vacuous: re-scoring in index order (PMAT's bug) breaks it."""
    model = small_model("rpmat", n_epochs=1)
    model.learn(32)  # fills the buffer
    batch = next(model.rollout_buffer.get(32))
    wrong = batch._replace(orders=th.arange(3).expand_as(batch.orders).contiguous())
    losses = model.compute_losses(wrong, 0.2, None, 0.2, deviations=True)
    assert float(losses["max_action_ratio_dev"]) > 1e-3


def _decoder_inputs(discrete: bool, batch: int = 4, n: int = 5, dim: int = 3):
    th.manual_seed(0)
    o_hat = th.randn(batch, n, 32)
    order = th.stack([th.randperm(n) for _ in range(batch)])
    if discrete:
        mask = (th.rand(batch, n, dim) > 0.3).float()
        mask[..., 0] = 1.0
    else:
        mask = th.ones(batch, n, dim)
        mask[:, 0, 1:] = 0.0  # agent 0 has one real dimension
    return o_hat, order, mask


@pytest.mark.parametrize("discrete", [True, False])
def test_causality_later_actions_do_not_change_earlier_log_probs(discrete):
    decoder = OrderedDecoder(3, discrete, n_embd=32, n_head=2, n_block=2)
    o_hat, order, mask = _decoder_inputs(discrete)
    actions = decoder.generate(o_hat, order, mask).actions
    base, _ = decoder.evaluate(o_hat, order, actions, mask)
    base_pos = to_order(base, order)
    for k in range(order.shape[1] - 1):
        changed = to_order(actions.clone(), order)
        changed[:, k] = (changed[:, k] + 1) % 3 if discrete else changed[:, k] + 0.7
        new, _ = decoder.evaluate(o_hat, order, from_order(changed, order), mask)
        new_pos = to_order(new, order)
        assert th.allclose(new_pos[:, :k], base_pos[:, :k], atol=1e-6)  # predecessors untouched
        assert not th.allclose(new_pos[:, k + 1 :], base_pos[:, k + 1 :], atol=1e-4)  # successors see it


@pytest.mark.parametrize("n_head,n_block", [(1, 1), (2, 2), (4, 1)])
@pytest.mark.parametrize("discrete", [True, False])
def test_kv_cache_equals_full_recompute(discrete, n_head, n_block):
    decoder = OrderedDecoder(3, discrete, n_embd=32, n_head=n_head, n_block=n_block)
    o_hat, order, mask = _decoder_inputs(discrete)
    th.manual_seed(7)
    cached = decoder.generate(o_hat, order, mask)
    th.manual_seed(7)
    full = generate_recomputed(decoder, o_hat, order, mask)
    assert th.allclose(cached.actions.float(), full.actions.float(), atol=1e-5)
    assert th.allclose(cached.log_prob, full.log_prob, atol=1e-5)
    # and both equal the teacher-forced pass used in training
    teacher, _ = decoder.evaluate(o_hat, order, cached.actions, mask)
    assert th.allclose(teacher, cached.log_prob, atol=1e-5)
    # masked actions are never generated
    if discrete:
        chosen = mask.gather(-1, cached.actions.unsqueeze(-1))
        assert (chosen == 1).all()


@pytest.mark.parametrize("discrete", [True, False])
def test_kv_cache_follows_weight_updates(discrete):
    """Cached decoding refolds the weights after every change, except inside fixed_weights()."""
    decoder = OrderedDecoder(3, discrete, n_embd=32, n_head=1, n_block=1)
    o_hat, order, mask = _decoder_inputs(discrete)

    def greedy(mode: str = "cache", rows: int = 4) -> th.Tensor:  # actions and log-probs, flat
        generate = decoder.generate if mode == "cache" else partial(generate_recomputed, decoder)
        out = generate(o_hat[:rows], order[:rows], mask[:rows], deterministic=True)
        return th.cat([out.actions.float().flatten(1), out.log_prob], dim=1)

    first = decoder.generate(o_hat, order, mask, deterministic=True)
    before = greedy()

    def update(fused: bool) -> None:
        optimizer = th.optim.Adam(decoder.parameters(), lr=0.05, fused=fused)  # fused: no version bumps
        loss, _ = decoder.evaluate(o_hat, order, first.actions, mask)
        optimizer.zero_grad()
        (-loss.sum()).backward()
        optimizer.step()

    saved = {k: v.clone() for k, v in decoder.state_dict().items()}
    for fused in (False, True):
        update(fused)
        cached = greedy()
        assert not th.allclose(cached, before, atol=1e-3)  # the step changed the policy
        assert th.allclose(cached, greedy("recompute"), atol=1e-5)
    decoder.load_state_dict(saved)
    assert th.allclose(greedy(), before, atol=1e-6)

    with decoder.fixed_weights():  # a rollout: folded once per batch size, then reused
        kept = greedy()
        assert th.allclose(greedy(rows=2), kept[:2], atol=1e-6)
        states = dict(decoder.kept_incremental or {})
        assert len(states) == 2
        assert greedy().equal(kept)
        assert all(decoder.kept_incremental[key] is state for key, state in states.items())  # reused
        update(True)  # weights change after the block
    assert decoder.kept_incremental is None
    fresh = greedy()
    assert th.allclose(fresh, greedy("recompute"), atol=1e-5)
    assert not th.allclose(fresh, kept, atol=1e-3)


@pytest.mark.parametrize("discrete", [True, False])
def test_generated_actions_follow_the_conditionals(discrete):
    """The pre-drawn sampling noise gives samples of each position's own distribution."""
    decoder = OrderedDecoder(3, discrete, n_embd=16, n_head=1, n_block=1, log_std_init=-0.5)
    batch = 4000
    o_hat = th.randn(1, 2, 16).expand(batch, -1, -1)
    order = th.tensor([1, 0]).expand(batch, -1)
    mask = th.tensor([[1.0, 0.0, 1.0], [1.0, 1.0, 1.0]]).expand(batch, -1, -1) if discrete else None
    th.manual_seed(3)
    out = decoder.generate(o_hat, order, mask)
    first = out.actions[:, 1]  # agent 1 acts first: its conditional does not depend on anyone
    tokens = decoder.shifted_tokens(to_order(out.actions[:1], order[:1]))
    feats = decoder.features(tokens, to_order(o_hat[:1], order[:1]))
    dist = decoder.distribution(feats, None if mask is None else to_order(mask[:1], order[:1]))
    if discrete:
        probs = dist.logits[0, 0].exp()
        freq = th.bincount(first, minlength=3).float() / batch
        assert th.allclose(freq, probs, atol=0.03), (freq, probs)
        assert (out.actions[:, 0] != 1).all()  # agent 0's action 1 is masked
    else:
        mean, std = dist.mean[0, 0], dist.log_std[0, 0].exp()
        assert th.allclose(first.mean(0), mean, atol=0.05)
        assert th.allclose(first.std(0), std, rtol=0.08)


def test_acting_reads_the_window_run_that_training_recomputes():
    """The window memory carries one GRU run per window position; acting reads the run of the
    window's length, training reruns the GRU over the window: the same role logits, while the
    window slides and across episode starts (starts at t = 0 and t = 7, window of 3)."""
    policy = small_model("rpmat_window", policy_kwargs=dict(history_len=3)).policy
    th.manual_seed(2)
    steps = th.randn(12, 2, policy.n_agents, policy.obs_dim)  # (time, batch, n, obs_dim)
    starts = th.zeros(12, 2, dtype=th.bool)
    starts[0] = True
    starts[7, 1] = True
    memory = None
    raw: list[th.Tensor] = []
    for t in range(12):
        memory = policy.advance_memory(memory, steps[t], starts[t])
        raw = [*raw[-2:], steps[t]]
        window = th.stack([th.zeros_like(steps[0])] * (3 - len(raw)) + raw, dim=1)  # right-aligned
        th.testing.assert_close(memory.observations, window)
        acted = memory.read(policy.role_encoder)
        trained = WindowBatch(window, memory.length).read(policy.role_encoder)
        th.testing.assert_close(acted.logits, trained.logits, atol=1e-5, rtol=0)
    assert memory.length.tolist() == [3, 3]  # env 1 restarted at t = 7: 5 steps since, capped at 3


@pytest.mark.parametrize("preset", ["rpmat", "pmat", "rpmat_fix"])
def test_relabelling_agents_permutes_scores_and_actions(preset):
    model = small_model(preset)
    policy = model.policy
    env = make_order_game()
    obs, _ = env.reset(seed=3)
    obs_t = obs_as_tensor({k: v[None] for k, v in obs.items()}, "cpu")
    perm = th.tensor([2, 0, 1])
    permuted = {k: v[:, perm] if k != "state" else v for k, v in obs_t.items()}
    memory = policy.advance_memory(None, obs_t["obs"], None)
    memory_p = policy.advance_memory(None, permuted["obs"], None)
    out = policy.act(obs_t, memory, deterministic=True)
    out_p = policy.act(permuted, memory_p, deterministic=True)
    assert th.allclose(out_p.scores, out.scores[:, perm], atol=1e-5)
    assert th.equal(out_p.actions, out.actions[:, perm])
    assert th.equal(perm[out_p.order], out.order)  # the same agents act in the same order


def test_mat_fixed_order_is_not_equivariant_but_index_ordered():
    model = small_model("mat")
    obs = obs_as_tensor({k: v[None] for k, v in make_order_game().reset(seed=0)[0].items()}, "cpu")
    out = model.policy.act(obs)
    assert th.equal(out.order[0], th.arange(3))
    assert model.policy.scorer is None and not model.policy.learns_order


def _grad_norm(module: th.nn.Module) -> float:
    return sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)


def test_rank_loss_reaches_rgca_and_role_encoder_role_losses_reach_role_encoder():
    model = small_model("rpmat")
    model.learn(32)
    policy = model.policy
    batch = next(model.rollout_buffer.get(32))
    losses = model.compute_losses(batch, 0.2, None, 0.2)
    policy.zero_grad()
    losses["rank_loss"].backward()
    assert _grad_norm(policy.scorer) > 0
    assert _grad_norm(policy.role_encoder.gru) > 0
    assert _grad_norm(policy.decoder) == 0  # the order term does not train the decoder
    for name in ("distinct_loss", "consist_loss"):
        policy.zero_grad()
        losses = model.compute_losses(batch, 0.2, None, 0.2)
        losses[name].backward()
        assert _grad_norm(policy.role_encoder) > 0, name
        assert _grad_norm(policy.scorer) == 0 and _grad_norm(policy.decoder) == 0


def test_order_entropy_enters_the_graph_only_with_its_coefficient():
    """``order_ent_coef=0`` (the default): the order entropy is logged, computed without a graph
    (the same number); with a coefficient its gradient reaches the scorer."""
    model = small_model("rpmat")
    model.learn(32)
    batch = next(model.rollout_buffer.get(32))
    values = {}
    for coef in (0.0, 0.5):
        model.order_ent_coef = coef
        losses = model.compute_losses(batch, 0.2, None, 0.2)
        values[coef] = float(losses["order_entropy"])
        assert losses["order_entropy"].requires_grad == (coef != 0)
    model.policy.zero_grad()
    (-losses["order_entropy"]).backward()
    assert _grad_norm(model.policy.scorer) > 0
    assert values[0.0] == values[0.5]


@pytest.mark.parametrize("preset,has_rank,has_roles", [
    ("mat", False, False), ("mat_random", False, False), ("pmat", True, False),
    ("rpmat_fix", True, False), ("rpmat_random", True, False), ("rpmat", True, True),
])
def test_loss_terms_per_preset(preset, has_rank, has_roles):
    model = small_model(preset, n_epochs=1)
    model.learn(32)
    losses = model.compute_losses(next(model.rollout_buffer.get(32)), 0.2, None, 0.2)
    assert ("rank_loss" in losses) == has_rank
    assert ("distinct_loss" in losses) == ("consist_loss" in losses) == has_roles
    logged = model.logger.name_to_value
    assert ("train/rank_loss" in logged) == has_rank


def test_gradient_norm_is_logged_before_the_clip():
    """train/grad_norm is the total gradient norm before the clip; the clipped share counts the minibatches above it."""
    logged = {}
    for max_norm in (1e-8, 1e8):
        model = small_model("rpmat", n_epochs=2, batch_size=16, max_grad_norm=max_norm)
        model.learn(32)
        logged[max_norm] = dict(model.logger.name_to_value)
    for values in logged.values():
        assert values["train/grad_norm"] > 1e-6
    assert logged[1e-8]["train/grad_clipped_share"] == 1.0
    assert logged[1e8]["train/grad_clipped_share"] == 0.0
    # the same seed and data: the first minibatch's norm does not depend on the clip, later ones do
    assert logged[1e-8]["train/grad_norm"] != logged[1e8]["train/grad_norm"]


def test_role_history_restarts_at_episode_boundaries():
    th.manual_seed(0)
    encoder = RoleEncoder(obs_dim=6, n_roles=3, hidden=16)
    history = th.randn(2, 5, 4, 6)
    length = th.tensor([2, 2])
    other = history.clone()
    other[:, :3] = th.randn(2, 3, 4, 6)  # change everything before the episode started
    a, b = encoder(history, length), encoder(other, length)
    assert th.allclose(a.logits, b.logits, atol=1e-6)
    longer = encoder(other, th.tensor([5, 5]))
    assert not th.allclose(longer.logits, a.logits, atol=1e-3)


def _episode_actions(model, env, seed: int, steps: int = 8) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    state, start, out = None, np.array([True]), []
    for _ in range(steps):
        action, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
        out.append(np.asarray(action, dtype=np.float64).ravel())
        obs, _, terminated, truncated, _ = env.step(action)
        start = np.array([terminated or truncated])
        if start[0]:
            obs, _ = env.reset()
    return np.stack(out)


@pytest.mark.parametrize("env_kind", ["discrete", "continuous"])
def test_save_load_round_trip(tmp_path, env_kind):
    model = small_model("rpmat", env_kind)
    model.learn(32)
    path = tmp_path / "model.zip"
    model.save(path)
    env = TEST_ENVS[env_kind]()
    expected = _episode_actions(model, env, seed=5)
    for loader in (RPMAT.load, PPO.load):
        loaded = loader(path, device="cpu")
        for (name, p), (_, q) in zip(model.policy.state_dict().items(), loaded.policy.state_dict().items()):
            assert th.equal(p, q), name
        np.testing.assert_allclose(_episode_actions(loaded, env, seed=5), expected, atol=1e-6)
    resumed = RPMAT.load(path, env=DummyVecEnv([TEST_ENVS[env_kind]] * 2), device="cpu")
    before = {k: v.clone() for k, v in resumed.policy.state_dict().items()}
    steps = resumed.num_timesteps
    resumed.learn(32, reset_num_timesteps=False)
    assert resumed.num_timesteps == steps + 32
    assert "train/rank_loss" in resumed.logger.name_to_value and "train/consist_loss" in resumed.logger.name_to_value
    assert any(not th.equal(before[k], v) for k, v in resumed.policy.state_dict().items())


def test_same_seed_same_training():
    params = []
    for _ in range(2):
        model = small_model("rpmat", seed=11)
        model.learn(64)
        params.append(th.cat([p.detach().ravel() for p in model.policy.parameters()]))
    assert th.equal(params[0], params[1])
    other = small_model("rpmat", seed=12)
    other.learn(64)
    assert not th.equal(params[0], th.cat([p.detach().ravel() for p in other.policy.parameters()]))


def test_per_agent_gae_matches_hand_written_loop():
    """GAE(0.9, 0.8) per agent, from the env's team rewards, the values, terminations and truncations.

    The dying team's episodes last 4 steps and end alternately by a time limit and by termination,
    so a 14-step rollout holds a truncation (t = 3, 11) and a termination (t = 7) in mid-rollout
    and ends in mid-episode. At a truncation each agent's reward is bootstrapped with its own value
    of the terminal observation; at a termination it is not. The value normaliser is set away from
    the identity, so that every value (each bootstrap included) is far from 0 whatever the weights.
    """
    gamma, lam = 0.9, 0.8
    venv = DummyVecEnv([make_dying_team] * 2)
    model = make_model("rpmat", venv, seed=0, policy_kwargs=SMALL_POLICY,
                       **{**SMALL, "n_steps": 14, "batch_size": 28, "gamma": gamma, "gae_lambda": lam})
    policy = model.policy
    policy.value_norm.mean.fill_(2.0)
    policy.value_norm.var.fill_(0.25)
    recorder = StepRecorder()
    buf = collect_rollout(model, recorder)  # no training: the policy is the one that acted
    T, E, n = buf.buffer_size, buf.n_envs, buf.n_agents
    rewards, dones = np.stack(recorder.rewards), np.stack(recorder.dones)  # (T, E): team reward, episode end

    def value(obs: dict) -> np.ndarray:  # (batch, n) per-agent values
        return policy.agent_values(obs_as_tensor(obs, "cpu")).numpy().astype(np.float64)

    values = value({k: v.reshape(T * E, *v.shape[2:]) for k, v in buf.observations.items()}).reshape(T, E, n)
    last_values = value(model._last_obs)  # (E, n): the observation after the rollout's last step
    truncated = np.zeros((T, E), dtype=bool)
    bootstrap = np.zeros((T, E, n))
    for t, step_infos in enumerate(recorder.infos):
        for e, info in enumerate(step_infos):
            if dones[t, e] and info["TimeLimit.truncated"]:
                truncated[t, e] = True
                bootstrap[t, e] = value({k: v[None] for k, v in info["terminal_observation"].items()})[0]
    terminated = dones & ~truncated
    assert truncated[: T - 1].any() and terminated[: T - 1].any()  # both kinds of end, in mid-rollout
    assert not dones[T - 1].any()  # the last step bootstraps from last_values
    assert np.abs(bootstrap[truncated]).min() > 0.5

    for e in range(E):
        gae = np.zeros(n)
        for t in reversed(range(T)):
            next_value = last_values[e] if t == T - 1 else values[t + 1, e]
            non_terminal = 0.0 if dones[t, e] else 1.0
            reward = rewards[t, e] + gamma * bootstrap[t, e]  # bootstrap is 0 except at truncations
            delta = reward + gamma * non_terminal * next_value - values[t, e]
            gae = delta + gamma * lam * non_terminal * gae
            np.testing.assert_allclose(buf.agent_advantages[t, e], gae, rtol=1e-5, atol=1e-5, err_msg=f"t={t} e={e}")
            np.testing.assert_allclose(buf.agent_returns[t, e], gae + values[t, e], rtol=1e-5, atol=1e-5)


def test_value_norm_tracks_returns():
    model = small_model("mat", n_epochs=1)
    model.learn(32)
    norm = model.policy.value_norm
    buf = model.rollout_buffer
    alive = buf.observations["alive"] > 0.5
    assert float(norm.mean) == pytest.approx(float(buf.agent_returns[alive].mean()), abs=1e-5)
    assert float(norm.var) == pytest.approx(float(buf.agent_returns[alive].var()), rel=1e-4)


def test_bad_configuration_errors():
    venv = DummyVecEnv([make_order_game])
    with pytest.raises(ValueError, match="order must be one of"):
        RPMAT("RPMATPolicy", venv, policy_kwargs=dict(order="sorted"))
    with pytest.raises(ValueError, match="only shape a learned order"):
        RPMAT("RPMATPolicy", venv, policy_kwargs=dict(order="fixed", roles="learned"))
    with pytest.raises(ValueError, match="rank_coef"):
        RPMAT("RPMATPolicy", venv, rank_coef=-1.0)
    with pytest.raises(TypeError, match=r"unknown keyword argument\(s\) scoer_scale; known: .*score_scale"):
        make_model("rpmat", venv, policy_kwargs=dict(n_embd=16, scoer_scale=5))
    with pytest.raises(ValueError, match="gSDE"):
        RPMAT("RPMATPolicy", venv, use_sde=True)
    import gymnasium as gym
    with pytest.raises(ValueError, match="needs the joint multi-agent env"):
        RPMAT("RPMATPolicy", DummyVecEnv([lambda: gym.make("CartPole-v1")]))
