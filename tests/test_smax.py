"""SMAX (jaxmarl) adapter: PettingZoo API, masks, deaths, win flag, seeding, joint env."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("jaxmarl", reason="install the smax extra: scripts/install_smax.sh")

from envs.smax import SMAXParallelEnv, make_smax  # noqa: E402

pytestmark = pytest.mark.smax

ATTACK0 = 5  # SMAX: 4 moves, stop (4), then one attack action per enemy


def _attack_or_stop(env: SMAXParallelEnv, infos: dict) -> dict:
    """Attack the first enemy in range, else stop."""
    actions = {}
    for agent in env.agents:
        targets = np.flatnonzero(infos[agent]["action_mask"][ATTACK0:])
        actions[agent] = ATTACK0 + int(targets[0]) if len(targets) else env.noop_action
    return actions


def _play(env: SMAXParallelEnv, policy, seed: int = 0) -> tuple[list, dict, int]:
    """Run one episode; return (per step: agents before, terminations, truncations, agents after,
    infos), the last infos and the length."""
    _, infos = env.reset(seed=seed)
    history, steps = [], 0
    while env.agents:
        before = list(env.agents)
        _, rewards, terms, truncs, infos = env.step(policy(env, infos))
        assert set(rewards) == set(terms) == set(truncs) == set(infos) == set(before)
        history.append((before, terms, truncs, list(env.agents), infos))
        steps += 1
        assert steps <= env.max_steps
    return history, infos, steps


def test_paper_map_spaces():
    env = make_smax("3s5z_vs_3s6z")
    assert env.possible_agents == [f"ally_{i}" for i in range(8)]
    assert env.observation_space("ally_0").shape == (218,)
    assert env.state_space.shape == (204,)
    assert env.action_space("ally_7").n == 14
    assert env.noop_action == 4
    obs, infos = env.reset(seed=0)
    assert set(obs) == set(env.possible_agents) and env.state().shape == (204,)
    for agent in env.agents:
        assert obs[agent] in env.observation_space(agent)
        assert infos[agent]["action_mask"].shape == (14,) and infos[agent]["won"] == 0.0


def test_mmm2_is_not_in_smax():
    with pytest.raises(ValueError, match="medivac"):
        make_smax("MMM2")


def test_parallel_api():
    from pettingzoo.test import parallel_api_test

    parallel_api_test(make_smax("3m"), num_cycles=60)


def test_masked_attacks_do_nothing():
    """At reset the teams stand 16 apart (attack range 6): attacks are masked, and taking them
    anyway deals no damage (the team reward, enemy health removed, stays 0)."""
    env = make_smax("3m")
    _, infos = env.reset(seed=0)
    for agent in env.agents:
        mask = infos[agent]["action_mask"]
        assert mask[env.noop_action] == 1 and not mask[ATTACK0:].any()
    _, rewards, *_ = env.step({a: ATTACK0 for a in env.agents})
    assert all(r == 0.0 for r in rewards.values())


def test_deaths_remove_agents_and_loss_is_not_a_win():
    """Allies that only stop are shot one by one: each is terminated at its death step, then
    gone; the battle is lost (won = 0) and nobody is truncated."""
    env = make_smax("3m")
    history, infos, _ = _play(env, lambda e, i: {a: e.noop_action for a in e.agents})
    died = 0
    for before, terms, truncs, after, step_infos in history:
        assert not any(truncs.values())
        assert after == [a for a in before if not terms[a]]
        died += sum(terms.values())
        for agent in before:
            if terms[agent]:  # a dead unit can only take the no-op
                assert np.flatnonzero(step_infos[agent]["action_mask"]).tolist() == [env.noop_action]
    assert died == 3 and len(history) > 1 and history[0][3] == history[0][0]
    assert all(info["won"] == 0.0 for info in infos.values())


def test_win_flag_at_episode_end():
    env = make_smax("3m", enemy_shoots=False)
    history, infos, _ = _play(env, _attack_or_stop)
    before, terms, truncs, after, _ = history[-1]
    assert after == [] and all(terms.values()) and not any(truncs.values())
    assert all(info["won"] == 1.0 for info in infos.values())
    assert all(info["won"] == 0.0 for step in history[:-1] for info in step[4].values())


def test_step_limit_truncates():
    env = make_smax("3m", enemy_shoots=False, max_steps=5)
    history, infos, steps = _play(env, lambda e, i: {a: e.noop_action for a in e.agents})
    assert steps == 5
    _, terms, truncs, _, _ = history[-1]
    assert all(truncs.values()) and not any(terms.values())
    assert all(info["won"] == 0.0 for info in infos.values())


def test_seeding_reproduces():
    env_a, env_b = make_smax("3m"), make_smax("3m")
    obs_a, _ = env_a.reset(seed=7)
    obs_b, _ = env_b.reset(seed=7)
    obs_c, _ = env_b.reset(seed=8)
    assert all(np.array_equal(obs_a[k], obs_b[k]) for k in obs_a)
    assert not all(np.array_equal(obs_a[k], obs_c[k]) for k in obs_a)
    env_b.reset(seed=7)
    for _ in range(3):
        actions = {a: env_a.noop_action for a in env_a.agents}
        step_a, step_b = env_a.step(actions), env_b.step(actions)
        assert all(np.array_equal(step_a[0][k], step_b[0][k]) for k in step_a[0])
        assert step_a[1] == step_b[1]
    assert np.array_equal(env_a.state(), env_b.state())


# -- through the registry's joint env -----------------------------------------------------------
def test_registry_names():
    import envs

    for name, n_agents, n_actions in (("smax_3s5z_vs_3s6z", 8, 14), ("smax_3m", 3, 8), ("smax_2s3z", 5, 10)):
        env = envs.make_env(name)
        assert (env.n_agents, env.n_actions, env.noop_action) == (n_agents, n_actions, 4)
        assert env.state_dim == env.par_env.state_space.shape[0]


def test_joint_env_checkers():
    import warnings

    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    import envs

    env = envs.make_env("smax_3m")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unbounded Box and 2-D observation notices
        gym_check_env(env, skip_render_check=True)
        sb3_check_env(env)


def test_joint_env_dead_agents_masks_and_win():
    """Through the joint env: masks match SMAX's, a dead agent has alive = 0 and only the no-op,
    ``won`` reaches the joint info at the episode end, and seeding reproduces the start."""
    import envs

    env = envs.make_env("smax_3m")
    obs, info = env.reset(seed=0)
    again, _ = env.reset(seed=0)
    for key in obs:
        np.testing.assert_array_equal(obs[key], again[key])
    assert info["won"] == 0.0 and obs["alive"].tolist() == [1.0, 1.0, 1.0]
    assert obs["action_mask"][:, ATTACK0:].sum() == 0  # nobody in range at the start
    dead_seen, done = False, False
    while not done:
        action = np.full(env.n_agents, env.noop_action)  # stand still: the enemy shoots us down
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        dead = obs["alive"] == 0.0
        if dead.any() and not done:
            dead_seen = True
            rows = obs["action_mask"][dead]
            assert (rows.sum(axis=1) == 1).all() and (rows[:, env.noop_action] == 1).all()
            assert (obs["action_mask"][~dead, env.noop_action] == 1).all()
    assert dead_seen and terminated and not truncated and info["won"] == 0.0

    env = envs.make_env("smax_3m", enemy_shoots=False)
    obs, info = env.reset(seed=0)
    done = False
    while not done:
        mask = obs["action_mask"]
        attack = mask[:, ATTACK0:].argmax(axis=1) + ATTACK0
        action = np.where(mask[:, ATTACK0:].any(axis=1), attack, env.noop_action)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
    assert terminated and info["won"] == 1.0
