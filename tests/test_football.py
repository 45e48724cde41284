"""Google Research Football adapter: PettingZoo API, joint env checkers, score metric, seeding."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gfootball", reason="install the football extra: scripts/install_football.sh")

import envs  # noqa: E402
from envs.football import FootballParallelEnv, make_grf  # noqa: E402

pytestmark = pytest.mark.football

RIGHT_UP, RIGHT_DOWN, SHOT, IDLE = 4, 6, 12, 0  # gfootball's default action set


def test_import_envs_keeps_gym_out():
    """``import envs`` must not import gym / gfootball (nor jax): only building an env does."""
    code = "import sys, envs; print([m for m in ('gym', 'gfootball', 'jax') if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("name, n_agents", [("grf_3v1", 3), ("grf_counterattack_easy", 4), ("grf_pass_shoot", 2)])
def test_registry_scenarios(name, n_agents):
    env = envs.make_env(name)
    try:
        assert env.n_agents == n_agents and env.discrete and env.n_actions == 19
        assert env.state_dim == 115 and env.obs_dim == 115 + n_agents
        obs, info = env.reset(seed=0)
        assert obs["alive"].tolist() == [1.0] * n_agents
        assert obs["action_mask"].min() == 1.0  # every action is always available
        assert info == {"score_reward": 0.0, "score": 0.0}
        np.testing.assert_array_equal(obs["state"], obs["obs"][0, :115])
    finally:
        env.close()


def test_parallel_api():
    from pettingzoo.test import parallel_api_test

    env = make_grf("academy_3_vs_1_with_keeper")
    parallel_api_test(env, num_cycles=50)
    env.close()


def test_joint_env_checkers():
    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = envs.make_env("grf_3v1")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unbounded Box and 2-D observation notices
        gym_check_env(env, skip_render_check=True)
        sb3_check_env(env)
    env.close()


def test_score_metric():
    """Run-then-shoot episodes: ``score`` is 0 until a goal, 1 from the goal on, and a goal
    ends the episode as a termination. At least one of these short plays scores."""
    env = make_grf("academy_3_vs_1_with_keeper", rewards="scoring")
    goals = 0
    for direction, run in ((RIGHT_UP, 1), (RIGHT_UP, 3), (RIGHT_DOWN, 1)):
        for seed in range(3):
            env.reset(seed=seed)
            t, scored = 0, False
            while env.agents:
                action = direction if t < run else SHOT
                _, rewards, terms, truncs, infos = env.step({a: action for a in env.agents})
                info = infos["player_0"]
                scored = scored or info["score_reward"] > 0
                assert info["score"] == float(scored)
                assert all(r == info["score_reward"] for r in rewards.values())  # "scoring" only
                t += 1
            assert terms["player_0"] and not truncs["player_0"]
            goals += scored
    env.close()
    assert goals >= 1


def test_step_limit_truncates():
    env = make_grf("academy_3_vs_1_with_keeper", max_steps=3)
    env.reset(seed=0)
    for _ in range(3):
        assert env.agents
        _, _, terms, truncs, _ = env.step({a: IDLE for a in env.agents})
    assert env.agents == [] and all(truncs.values()) and not any(terms.values())
    env.reset(seed=1)  # a reset in the middle of the engine's episode works
    assert env.agents == env.possible_agents
    env.close()


def _trajectory(env: FootballParallelEnv, seed: int, actions: np.ndarray) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    states = [obs["player_0"]]
    for action in actions:
        if not env.agents:
            obs, _ = env.reset()
        else:
            obs, *_ = env.step({a: action[i] for i, a in enumerate(env.agents)})
        states.append(obs["player_0"])
    return np.array(states)


def test_seeding_reproduces():
    actions = np.random.default_rng(0).integers(0, 19, (60, 3))
    env_a, env_b = make_grf(), make_grf()
    first = _trajectory(env_a, 5, actions)
    np.testing.assert_array_equal(first, _trajectory(env_b, 5, actions))
    np.testing.assert_array_equal(first, _trajectory(env_a, 5, actions))
    assert not np.array_equal(first, _trajectory(env_b, 6, actions))
    env_a.close()
    env_b.close()


def test_bad_arguments():
    with pytest.raises(ValueError, match="rewards"):
        FootballParallelEnv(rewards="scoring,goals")
    with pytest.raises(ValueError, match="n_agents"):
        FootballParallelEnv(scenario="11_vs_11_stochastic")


def test_a_training_run_prints_no_gym_notice_and_ends_with_the_score_rate(tmp_path):
    """gym's "unmaintained" notice is dropped in the main process and in the env workers; the summary
    gives GRF's score rate (the paper's metric) beside the return."""
    root = Path(__file__).resolve().parent.parent
    argv = [sys.executable, str(root / "train.py"), "--algo", "mappo", "--env", "grf_3v1", "-n", "64", "--n-envs", "2",
            "--vec-env", "subproc", "--hyperparams", "n_steps:32", "batch_size:64", "--eval-freq", "32",
            "--eval-episodes", "1", "--save-freq", "0", "--no-progress", "-f", str(tmp_path)]
    proc = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "unmaintained" not in proc.stderr + proc.stdout
    (summary,) = [line for line in proc.stdout.splitlines() if line.startswith("evaluations")]
    assert re.search(r"last at 64 steps: score rate \d\.\d\d, return ", summary), summary
    (sampled,) = [line for line in proc.stdout.splitlines() if "with sampled actions" in line]  # on for grf_*
    assert re.search(r"with sampled actions: score rate \d\.\d\d, return ", sampled), sampled
