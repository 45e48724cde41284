"""Agents that die in mid-episode: the joint env's masks, the rollout's no-op actions and log-probs,
and losses that ignore the dead (``tests/dying_env.py``: agent i takes part in the first
``lifetimes[i] = (4, 2, 1)[i]`` steps of each 4-step episode)."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from conftest import TRANSFORMER_PRESETS
from dying_env import DyingTeam, alive_schedule, collect_rollout, make_dying_team
from pettingzoo.test import parallel_api_test
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_rpmat import make_model

NOOP = 2  # DyingTeam's no-op: not action 0, so a dead agent's action is not right by accident
SMALL = dict(n_steps=14, batch_size=28, n_epochs=1, learning_rate=1e-3)
SMALL_POLICY = dict(n_embd=32, history_len=4)


def _model(preset: str, discrete: bool = True):
    venv = DummyVecEnv([lambda: make_dying_team(discrete=discrete)] * 2)
    return make_model(preset, venv, seed=0, policy_kwargs=SMALL_POLICY, **SMALL)


def _episode_steps(starts: np.ndarray) -> np.ndarray:
    """Step within its episode of every stored step, ``(T, E)``, from the episode starts."""
    steps = np.zeros(starts.shape, dtype=np.int64)
    for t in range(1, len(starts)):
        steps[t] = np.where(starts[t], 0, steps[t - 1] + 1)
    return steps


@pytest.mark.parametrize("discrete", [True, False])
def test_dying_team_env_api_and_joint_masks(discrete):
    parallel_api_test(DyingTeam(discrete=discrete), num_cycles=20)
    env = make_dying_team(discrete=discrete)
    schedule = alive_schedule()
    obs, _ = env.reset(seed=0)
    for episode in range(2):
        for step in range(4):
            np.testing.assert_array_equal(obs["alive"], schedule[step])
            dead = schedule[step] == 0
            assert not obs["obs"][dead, :3].any()  # a dead agent's local observation is zeroed
            if discrete:  # only the no-op is left to a dead agent
                np.testing.assert_array_equal(obs["action_mask"][dead], np.eye(3)[[NOOP] * int(dead.sum())])
                assert obs["action_mask"][~dead].all()
            action = env.action_space.sample()  # DyingTeam raises if sent a dead agent's action
            obs, _, terminated, truncated, _ = env.step(action)
        assert (terminated, truncated) == ((False, True) if episode % 2 == 0 else (True, False))
        obs, _ = env.reset()


@pytest.mark.parametrize("preset", TRANSFORMER_PRESETS)
def test_rollout_gives_dead_agents_the_noop_with_probability_one(preset):
    """In an RPMAT rollout a dead agent is stored with alive = 0 and its no-op-only mask, takes the
    no-op with log-prob 0 (probability 1) and entropy 0, while the live agents choose among 3 actions."""
    model = _model(preset)
    buf = collect_rollout(model)
    alive, mask = buf.observations["alive"], buf.observations["action_mask"]  # (T, E, n), (T, E, n, A)
    np.testing.assert_array_equal(alive, alive_schedule()[_episode_steps(buf.episode_starts)])
    dead = alive == 0
    assert dead.sum() >= 10 and (~dead).sum() >= 10
    np.testing.assert_array_equal(mask[dead], np.tile(np.eye(3)[NOOP], (int(dead.sum()), 1)))
    actions = buf.actions.reshape(alive.shape)
    assert (actions[dead] == NOOP).all()
    assert (actions[~dead] != NOOP).any()
    assert np.abs(buf.agent_log_probs[dead]).max() < 1e-6
    assert buf.agent_log_probs[~dead].max() < -1e-3  # a live agent's choice is not forced

    batch = next(buf.get(buf.buffer_size * buf.n_envs))
    with th.no_grad():
        ev = model.policy.evaluate(batch.observations, batch.actions, batch.orders, batch.role_memory,
                                   role_noise=batch.role_noise)
    dead_b = batch.observations["alive"] == 0
    assert ev.agent_log_probs[dead_b].abs().max() < 1e-6 and ev.agent_entropy[dead_b].abs().max() < 1e-6
    assert ev.agent_entropy[~dead_b].min() > 1e-3
    th.testing.assert_close(ev.agent_log_probs, batch.old_agent_log_probs, atol=1e-5, rtol=0)  # ratios 1


@pytest.mark.parametrize("discrete", [True, False])
def test_losses_ignore_what_is_stored_for_dead_agents(discrete):
    """Eq 3, 4 and 13 average over live agents: changing a dead agent's stored log-prob, value,
    advantage or return changes no loss term; the same change on live agents does."""
    model = _model("rpmat", discrete)
    buf = collect_rollout(model)
    batch = next(buf.get(buf.buffer_size * buf.n_envs))
    alive = batch.observations["alive"]
    dead = alive == 0
    assert dead.any()
    terms = ("policy_loss", "value_loss", "entropy", "rank_loss", "approx_kl", "clip_fraction")

    def losses(where: th.Tensor) -> dict[str, float]:
        def shift(x: th.Tensor, by: float) -> th.Tensor:
            return th.where(where, x + by, x)
        changed = batch._replace(
            old_agent_log_probs=shift(batch.old_agent_log_probs, 3.0),
            old_agent_values=shift(batch.old_agent_values, -20.0),
            agent_advantages=shift(batch.agent_advantages, 100.0),
            agent_returns=shift(batch.agent_returns, 50.0),
        )
        with th.no_grad():
            out = model.compute_losses(changed, 0.2, None, 0.2)
        return {name: float(out[name]) for name in terms}

    base = losses(th.zeros_like(dead))
    on_dead = losses(dead)
    on_live = losses(~dead)
    for name in terms:
        assert on_dead[name] == pytest.approx(base[name], rel=1e-6, abs=1e-6), name
    for name in ("policy_loss", "value_loss", "rank_loss", "approx_kl"):
        assert abs(on_live[name] - base[name]) > 1e-3, name
