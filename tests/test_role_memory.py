"""The role encoder's recurrent memory (``role_memory="recurrent"``): same numbers as the window
inside it, exact replay in training, resets at episode starts, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from conftest import TEST_ENVS, make_toy_reach
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv
from test_rpmat import _episode_actions, _grad_norm, small_model

from sb3_rpmat import RPMAT, make_model
from sb3_rpmat.nn.role_encoder import RoleEncoder

RECURRENT = dict(policy_kwargs=dict(role_memory="recurrent"))


@pytest.mark.parametrize("env_kind", ["discrete", "continuous"])
def test_first_minibatch_ratios_are_one(env_kind):
    model = small_model("rpmat", env_kind, n_epochs=1, **RECURRENT)
    model.learn(32)
    assert model.rollout_buffer.role_state is not None
    assert max(model.first_minibatch_deviation.values()) <= 1e-5, model.first_minibatch_deviation


def test_one_step_per_observation_equals_the_window_gru():
    """Inside an episode shorter than the window the carried state is the window's GRU output."""
    th.manual_seed(0)
    encoder = RoleEncoder(obs_dim=6, n_roles=3, hidden=16)
    steps = th.randn(2, 5, 4, 6)  # (batch, time, n_agents, obs_dim), one episode from t = 0
    h = h_start = th.zeros(2, 4, 16)
    for t in range(5):
        length = th.full((2,), t + 1)
        h_next = encoder.step(steps[:, t], h)
        carried = encoder.from_states(h_next, h, length)
        window = encoder(steps[:, : t + 1], length)
        th.testing.assert_close(carried.logits, window.logits, atol=1e-5, rtol=0)
        if t:
            th.testing.assert_close(carried.prev_logits, window.prev_logits, atol=1e-5, rtol=0)
        if t >= 2:  # a window that starts later, from the carried state, gives the same output
            later = encoder(steps[:, 2 : t + 1], length - 2, h_start)
            th.testing.assert_close(later.logits, window.logits, atol=1e-5, rtol=0)
        if t == 1:
            h_start = h_next  # the state before step 2
        h = h_next


def test_step_runs_is_one_gru_step_of_every_run():
    th.manual_seed(1)
    encoder = RoleEncoder(obs_dim=6, n_roles=3, hidden=16)
    obs, runs = th.randn(2, 4, 6), th.randn(2, 5, 4, 16)  # (batch, n, obs), (batch, runs, n, hidden)
    stepped = encoder.step_runs(obs, runs)
    for r in range(5):
        th.testing.assert_close(stepped[:, r], encoder.step(obs, runs[:, r]), atol=1e-6, rtol=0)


def test_policy_matches_window_mode_until_the_window_slides():
    """Same weights, same observations: both memories give the same role logits for H steps."""
    window = small_model("rpmat", policy_kwargs=dict(history_len=4))
    carried = small_model("rpmat", policy_kwargs=dict(history_len=4, role_memory="recurrent"))
    carried.policy.load_state_dict(window.policy.state_dict())
    th.manual_seed(3)
    n = window.policy.n_agents
    obs = {"obs": th.randn(6, 1, n, window.policy.obs_dim)}
    states = {"window": (None, None), "carried": (None, None)}
    logits = {}
    for t in range(6):
        step = {**obs, "obs": obs["obs"][t]}
        start = th.tensor([t == 0])
        for name, model in (("window", window), ("carried", carried)):
            hist, length = model.policy.advance_history(*states[name], step["obs"], start)
            states[name] = (hist, length)
            _, role, _ = model.policy._role_vectors(step, hist, length, None, sample=False, incremental=True)
            logits[name] = role.logits
            if name == "carried":  # acting reads the carried state; training reruns the window: same logits
                _, again, _ = model.policy._role_vectors(step, hist, length, None, sample=False)
                th.testing.assert_close(again.logits, role.logits, atol=1e-5, rtol=0)
        if t < 4:
            th.testing.assert_close(logits["carried"], logits["window"], atol=1e-5, rtol=0)
    assert not th.allclose(logits["carried"], logits["window"], atol=1e-4)  # the window forgot t = 0, 1


def test_state_resets_at_episode_start_and_buffer_keeps_the_step_start_state():
    model = small_model("rpmat", n_epochs=1, n_envs=1, batch_size=16, **RECURRENT)
    policy = model.policy
    d = policy.obs_dim
    obs = th.randn(1, policy.n_agents, d)
    fresh, _ = policy.advance_history(None, None, obs, th.tensor([True]))
    mid, _ = policy.advance_history(fresh, th.tensor([1]), obs, th.tensor([False]))
    again, length = policy.advance_history(mid, th.tensor([2]), obs, th.tensor([True]))
    h = policy.role_hidden
    assert th.equal(fresh[:, -1, :, d : d + h], th.zeros(1, policy.n_agents, h))  # [obs, before, after]
    th.testing.assert_close(fresh[:, -1, :, d + h :], policy.role_encoder.step(obs, fresh[:, -1, :, d : d + h]))
    th.testing.assert_close(mid[:, -1, :, d : d + h], fresh[:, -1, :, d + h :])
    assert th.equal(again[:, -1], fresh[:, -1]) and int(length[0]) == 1
    model.learn(16)
    buffer = model.rollout_buffer
    state = buffer.role_state.reshape(16, policy.n_agents, -1)  # flattened env-major; one env
    starts = buffer.episode_starts.reshape(16)
    assert np.all(state[starts > 0.5] == 0) and np.all(np.abs(state[starts < 0.5]).sum(-1) > 0)
    assert buffer.role_state.nbytes / 16 == policy.n_agents * policy.role_hidden * 4


def test_training_windows_start_at_the_rollout_and_replay_the_carried_state():
    """Long episodes across rollouts: windows are cut at the rollout's first step, and rerunning the
    GRU from the stored state reproduces the logits of the one-step rollout computation."""
    venv = DummyVecEnv([lambda: make_toy_reach(episode_length=50)])  # episodes span several rollouts
    # learning rate 0: the weights after learn() are the ones that collected the last rollout
    model = make_model("rpmat", venv, seed=0, n_steps=8, batch_size=8, n_epochs=1, learning_rate=0.0,
                       policy_kwargs=dict(n_embd=32, history_len=4, role_memory="recurrent"))
    model.learn(16)
    buffer = model.rollout_buffer
    batch = next(buffer.get(8))
    in_order = buffer._get_samples(np.arange(8))  # one env: flat index = step
    lengths = in_order.history_length.numpy()
    policy = model.policy
    with th.no_grad():
        _, full, _ = policy._role_vectors(in_order.observations, in_order.history, in_order.history_length, None, False)
        # the state stored before step t + 1 is the one the rollout computed after step t
        carried = th.as_tensor(buffer.role_state[1:]) @ policy.role_encoder.prototypes().T
    assert lengths[0] == 1 and lengths[-1] == 4 and int(buffer.history_length.reshape(-1)[0]) > 1
    assert not buffer.episode_starts[1:].any()
    th.testing.assert_close(full.logits[:-1], carried, atol=1e-5, rtol=0)
    assert batch.history.shape[-1] == policy.obs_dim + policy.role_hidden
    assert max(model.first_minibatch_deviation.values()) <= 1e-5


def test_rank_and_role_losses_reach_the_gru():
    model = small_model("rpmat", **RECURRENT)
    model.learn(32)
    batch = next(model.rollout_buffer.get(32))
    policy = model.policy
    assert batch.history.shape[1:] == (policy.history_len, policy.n_agents, policy.obs_dim + policy.role_hidden)
    for name in ("rank_loss", "consist_loss"):
        model.policy.zero_grad()
        model.compute_losses(batch, 0.2, None, 0.2)[name].backward()
        assert _grad_norm(model.policy.role_encoder.gru) > 0, name


def test_checkpoint_keeps_the_memory_mode(tmp_path):
    model = small_model("rpmat", "continuous", **RECURRENT)
    model.learn(32)
    model.save(tmp_path / "model.zip")
    env = TEST_ENVS["continuous"]()
    expected = _episode_actions(model, env, seed=2)
    for loader in (RPMAT.load, PPO.load):
        loaded = loader(tmp_path / "model.zip", device="cpu")
        assert loaded.policy.role_memory == "recurrent"
        np.testing.assert_allclose(_episode_actions(loaded, env, seed=2), expected, atol=1e-6)
    resumed = RPMAT.load(tmp_path / "model.zip", env=DummyVecEnv([TEST_ENVS["continuous"]] * 2), device="cpu")
    resumed.learn(32, reset_num_timesteps=False)
    assert max(resumed.first_minibatch_deviation.values()) <= 1e-5


def test_unknown_memory_is_refused():
    with pytest.raises(ValueError, match="role_memory must be one of"):
        small_model("rpmat", policy_kwargs=dict(role_memory="lstm"))
