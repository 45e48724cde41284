"""BatchedSubprocVecEnv (several envs per worker), group steps, their VecNormalize, and RPMAT's
overlapped rollout on them."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest
from conftest import StopAt, make_order_game, make_toy_reach
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

from sb3_rpmat import make_model
from sb3_rpmat.common.batched_subproc import BatchedSubprocVecEnv, GroupedVecNormalize, env_groups
from sb3_rpmat.experiment import JointVecNormalize

# Workers are forked (a second to start, against ~2 s with forkserver). JAX, loaded by other test
# modules, warns about forking its threads; the workers here run MuJoCo / numpy envs only.
pytestmark = [pytest.mark.filterwarnings("ignore:os.fork\\(\\) was called:RuntimeWarning"),
              pytest.mark.usefixtures("first_minibatch_measured")]  # the tests read first_minibatch_deviation


def _fns(n: int, factory=make_toy_reach) -> list:
    return [partial(factory) for _ in range(n)]


def _reset_all(venvs, seed: int) -> None:
    for venv in venvs:
        venv.seed(seed)
        venv.reset()


def _draw(rng: np.random.Generator, venv) -> np.ndarray:
    """Uniform random actions for every env of ``venv``."""
    return rng.uniform(-1, 1, size=(venv.num_envs, *venv.action_space.shape)).astype(np.float32)


def _step_both(a, b, steps: int, seed: int = 0) -> None:
    """Step two vec envs of the same envs with the same random actions; compare everything."""
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        actions = _draw(rng, a)
        obs_a, rew_a, done_a, info_a = a.step(actions)
        obs_b, rew_b, done_b, info_b = b.step(actions)
        for key in obs_a:
            np.testing.assert_array_equal(obs_a[key], obs_b[key])
        np.testing.assert_array_equal(rew_a, rew_b)
        np.testing.assert_array_equal(done_a, done_b)
        for ia, ib in zip(info_a, info_b):
            assert ia.keys() == ib.keys()
            if "terminal_observation" in ia:
                for key in ia["terminal_observation"]:
                    np.testing.assert_array_equal(ia["terminal_observation"][key], ib["terminal_observation"][key])
            assert ia.get("TimeLimit.truncated") == ib.get("TimeLimit.truncated")


@pytest.mark.parametrize("n_envs,n_workers,n_groups", [(5, 2, 1), (4, 3, 1), (3, 1, 1), (5, 2, 2), (4, 1, 3)])
def test_batched_subproc_matches_dummy(n_envs, n_workers, n_groups):
    batched = BatchedSubprocVecEnv(_fns(n_envs), n_workers=n_workers, n_groups=n_groups, start_method="fork")
    dummy = DummyVecEnv(_fns(n_envs))
    try:
        assert batched.n_workers == n_workers and batched.n_groups == n_groups
        sizes = [s.stop - s.start for s in batched.slices]
        assert sum(sizes) == n_envs and max(sizes) - min(sizes) <= 1  # contiguous, near-equal groups
        for venv in (batched, dummy):
            venv.seed(7)
        first_a, first_b = batched.reset(), dummy.reset()
        for key in first_a:
            np.testing.assert_array_equal(first_a[key], first_b[key])
        assert batched.reset_infos == dummy.reset_infos
        _step_both(batched, dummy, 12)  # episodes of 5 steps: auto-resets included
        # attributes and methods reach the right envs, in order
        assert batched.get_attr("n_agents") == dummy.get_attr("n_agents")
        batched.set_attr("tag", "x", indices=[0, n_envs - 1])
        batched.set_attr("tag", "y", indices=[n_envs - 2])
        assert batched.get_attr("tag", indices=[n_envs - 1, n_envs - 2, 0]) == ["x", "y", "x"]  # in the order asked
        if n_envs > 3:  # env 1 has no tag
            with pytest.raises(AttributeError):
                batched.get_attr("tag", indices=[1])
        assert batched.env_method("get_wrapper_attr", "n_agents", indices=[n_envs - 1]) == [3]
        assert batched.env_is_wrapped(Monitor) == [False] * n_envs
    finally:
        batched.close()
        dummy.close()
    assert all(not p.is_alive() for p in batched.processes)


@pytest.mark.parametrize("n_workers", [1, 2])
def test_group_steps_give_the_same_transitions_and_check_their_use(n_workers):
    """One worker holding both groups answers them in any order they are waited for."""
    grouped = BatchedSubprocVecEnv(_fns(4), n_workers=n_workers, n_groups=2, start_method="fork")
    whole = BatchedSubprocVecEnv(_fns(4), n_workers=2, start_method="fork")
    try:
        _reset_all((grouped, whole), seed=1)
        rng = np.random.default_rng(0)
        for _ in range(7):
            actions = _draw(rng, grouped)
            for g in (1, 0):  # any order
                grouped.step_group_async(g, actions[grouped.slices[g]])
            parts = [grouped.step_group_wait(g) for g in (0, 1)]  # not the order sent
            obs, rew, done, _ = whole.step(actions)
            np.testing.assert_array_equal(np.concatenate([p[0]["obs"] for p in parts]), obs["obs"])
            np.testing.assert_array_equal(np.concatenate([p[1] for p in parts]), rew)
            np.testing.assert_array_equal(np.concatenate([p[2] for p in parts]), done)
        grouped.step_group_async(0, actions[:2])
        with pytest.raises(RuntimeError, match="still stepping"):
            grouped.step_group_async(0, actions[:2])
        with pytest.raises(RuntimeError, match="no step in flight"):
            grouped.step_group_wait(1)
        with pytest.raises(RuntimeError, match="in flight"):
            grouped.get_attr("n_agents")
    finally:
        grouped.close()  # waits for the step in flight
        whole.close()


def test_grouped_vec_normalize_keeps_the_statistics_of_whole_steps():
    norm_kwargs = dict(norm_reward=True, gamma=0.9)
    grouped = JointVecNormalize(BatchedSubprocVecEnv(_fns(4), n_workers=1, n_groups=2, start_method="fork"),
                                **norm_kwargs)
    whole = JointVecNormalize(BatchedSubprocVecEnv(_fns(4), n_workers=2, start_method="fork"), **norm_kwargs)
    try:
        _reset_all((grouped, whole), seed=3)
        rng = np.random.default_rng(0)
        for _ in range(9):
            actions = _draw(rng, grouped)
            outs = []
            for g, part in enumerate(env_groups(grouped) or []):
                grouped.step_group_async(g, actions[part])
                outs.append(grouped.step_group_wait(g))
            _, _, done, infos = whole.step(actions)
            np.testing.assert_array_equal(np.concatenate([o[2] for o in outs]), done)
            for key in ("obs", "state"):
                np.testing.assert_allclose(grouped.obs_rms[key].mean, whole.obs_rms[key].mean, rtol=1e-5, atol=1e-6)
                np.testing.assert_allclose(grouped.obs_rms[key].var, whole.obs_rms[key].var, rtol=1e-5, atol=1e-6)
                assert grouped.obs_rms[key].count == pytest.approx(whole.obs_rms[key].count)
            np.testing.assert_allclose(grouped.returns, whole.returns, rtol=1e-6)
            np.testing.assert_allclose(grouped.ret_rms.var, whole.ret_rms.var, rtol=1e-5)
            np.testing.assert_array_equal(grouped.get_original_obs()["obs"], whole.get_original_obs()["obs"])
            # the agent ids stay un-normalised in group steps too
            ids = np.concatenate([o[0]["obs"] for o in outs])[..., -3:]
            np.testing.assert_array_equal(ids, np.broadcast_to(np.eye(3, dtype=np.float32), ids.shape))
    finally:
        grouped.close()
        whole.close()


def test_env_groups_only_for_chains_that_pass_group_steps():
    batched = BatchedSubprocVecEnv(_fns(4), n_workers=1, n_groups=2, start_method="fork")
    single = BatchedSubprocVecEnv(_fns(2), n_workers=2, start_method="fork")  # one group
    try:
        assert env_groups(batched) == [slice(0, 2), slice(2, 4)]
        assert env_groups(GroupedVecNormalize(batched)) == [slice(0, 2), slice(2, 4)]
        assert env_groups(VecMonitor(batched)) is None  # its bookkeeping would be skipped
        assert env_groups(single) is None
        assert env_groups(DummyVecEnv(_fns(2))) is None
    finally:
        batched.close()
        single.close()


def _replay(env_factory, seed: int, actions: np.ndarray) -> tuple[list, list, list]:
    """Observations, rewards and episode starts an env gives for ``actions`` from ``reset(seed)``."""
    env = env_factory()
    obs, _ = env.reset(seed=seed)
    observed, rewards, starts = [], [], []
    start = True
    for action in actions:
        observed.append(obs["obs"])
        starts.append(start)
        obs, reward, term, trunc, _ = env.step(action)
        rewards.append(reward)
        start = term or trunc
        if start:
            obs, _ = env.reset()
    return observed, rewards, starts


@pytest.mark.parametrize("preset", ["rpmat_window", "rpmat"])
@pytest.mark.parametrize("normalize,overlap", [(False, True), (True, True), (False, False)])
def test_overlapped_rollout_stores_each_envs_own_trajectory(preset, normalize, overlap):
    """With group steps, every env's stored steps are that env's trajectory, and training
    re-scores them with the rollout's numbers (history windows and states lined up); the
    serial loop (overlap off) stores the same kind of record."""
    factory = partial(make_order_game, episode_length=3)
    venv = BatchedSubprocVecEnv([factory] * 4, n_workers=1, n_groups=2 if overlap else 1, start_method="fork")
    env = JointVecNormalize(venv, norm_reward=False) if normalize else venv
    model = make_model(preset, env, seed=0, n_steps=10, batch_size=40, n_epochs=1, gamma=0.0,
                       policy_kwargs=dict(n_embd=16, history_len=3))
    try:
        assert env_groups(model.env) == ([slice(0, 2), slice(2, 4)] if overlap else None)
        _, callback = model._setup_learn(40)
        assert model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=10)
        assert model.num_timesteps == 40
        buf = model.rollout_buffer
        actions = buf.actions.reshape(10, 4, -1)
        for e in range(4):  # make_vec_env seeds env e with seed + e
            raw_obs, rewards, starts = _replay(factory, e, actions[:, e].reshape(10, 3))
            np.testing.assert_array_equal(buf.episode_starts[:, e], np.asarray(starts, dtype=np.float32))
            np.testing.assert_allclose(buf.agent_rewards[:, e, 0], rewards)  # gamma 0: no time-limit bootstrap
            if not normalize:
                np.testing.assert_array_equal(buf.observations["obs"][:, e], np.asarray(raw_obs))
        model.train()
        assert max(model.first_minibatch_deviation.values()) <= 1e-5, model.first_minibatch_deviation
    finally:
        model.env.close()


def test_overlapped_rollout_stopped_by_a_callback_leaves_no_step_in_flight():
    venv = BatchedSubprocVecEnv([partial(make_order_game)] * 4, n_workers=2, n_groups=2, start_method="fork")
    model = make_model("rpmat", venv, seed=0, n_steps=10, batch_size=40, n_epochs=1,
                       policy_kwargs=dict(n_embd=16, history_len=3))
    try:
        _, callback = model._setup_learn(40, callback=StopAt(3))
        assert not model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=10)
        assert model.num_timesteps == 12 and not venv.waiting
        model.learn(40, reset_num_timesteps=False)  # and the env still works
    finally:
        venv.close()


@pytest.mark.parametrize(("name", "n_envs", "expected"), [
    ("grf_3v1", 8, "subproc"), ("grf_counterattack_easy", 2, "subproc"), ("grf_3v1", 1, "dummy"),
    ("order_game", 8, "dummy"), ("ant8x1", 40, "dummy"), ("smax_3m", 1, "jax"),
])
def test_auto_vec_env_per_family(name: str, n_envs: int, expected: str) -> None:
    """``--vec-env auto``: a process per env where the simulator is the cost (GRF, several envs), JAX for SMAX."""
    from sb3_rpmat.experiment import resolve_vec_env

    assert resolve_vec_env(name, "auto", n_envs) == expected
    assert resolve_vec_env(name, "dummy", n_envs) == "dummy"  # an explicit choice is kept
