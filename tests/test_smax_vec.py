"""SMAXVecEnv: the same numbers as N per-env adapters, the SB3 VecEnv contract, the library's selection."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

pytest.importorskip("jaxmarl", reason="install the smax extra: scripts/install_smax.sh")

from stable_baselines3.common.evaluation import evaluate_policy  # noqa: E402
from stable_baselines3.common.monitor import Monitor  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

import envs  # noqa: E402
from envs.smax_vec import OBS_KEYS, SMAXVecEnv  # noqa: E402
from sb3_rpmat.experiment import ExperimentError, JointVecNormalize, make_env, resolve_vec_env  # noqa: E402

pytestmark = pytest.mark.smax

N_ENVS, STEPS, SEED = 3, 90, 11
# (env, env_kwargs): a homogeneous map, a heterogeneous one (stalkers and zealots), both also with a
# step limit short enough that random play is often truncated by it
CASES = [("smax_3m", {}), ("smax_2s3z", {"max_steps": 30}), ("smax_3m", {"max_steps": 12})]


def _random_valid(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One available action per agent, drawn uniformly: ``mask`` ``(n_envs, n_agents, A)``."""
    scores = rng.random(mask.shape) * mask  # unavailable actions score 0
    return scores.argmax(axis=-1)  # (n_envs, n_agents)


def _rollout(venv: Any, steps: int, seed: int) -> dict[str, Any]:
    """Drive ``venv`` with random valid actions (the same stream for any venv); record everything."""
    rng = np.random.default_rng(seed)
    venv.seed(SEED)
    obs = venv.reset()
    record: dict[str, Any] = {"reset": obs, "reset_infos": [dict(i) for i in venv.reset_infos], "steps": []}
    for _ in range(steps):
        action = _random_valid(obs["action_mask"], rng)
        obs, rewards, dones, infos = venv.step(action)
        record["steps"].append((action, obs, rewards, dones, infos))
    venv.close()
    return record


@pytest.fixture(scope="module")
def rollouts() -> dict[int, tuple[dict, dict]]:
    """Per case: the vec env's and the per-env stack's rollout (compiled once for the module)."""
    out = {}
    for k, (name, kwargs) in enumerate(CASES):
        vec = make_env(name, kwargs, N_ENVS, seed=SEED, vec_env="jax")
        ref = make_env(name, kwargs, N_ENVS, seed=SEED, vec_env="dummy")
        assert isinstance(vec, SMAXVecEnv) and isinstance(ref, DummyVecEnv)
        out[k] = (_rollout(vec, STEPS, k), _rollout(ref, STEPS, k))
    return out


def _assert_obs_equal(a: dict, b: dict, where: str) -> None:
    assert set(a) == set(b) == set(OBS_KEYS), where
    for key in OBS_KEYS:
        assert a[key].dtype == b[key].dtype == np.float32, (where, key)
        np.testing.assert_array_equal(a[key], b[key], err_msg=f"{where}: {key}")


@pytest.mark.parametrize("case", range(len(CASES)), ids=[f"{n}{k or ''}" for n, k in CASES])
def test_same_numbers_as_the_per_env_adapter(rollouts, case):
    """Same keys and actions: identical observations (ids, state, alive, masks), rewards, dones and
    infos (won, is_success, agent_rewards, TimeLimit.truncated, episode r/l, terminal_observation)
    over several episode ends, with agents dying mid-episode."""
    vec, ref = rollouts[case]
    _assert_obs_equal(vec["reset"], ref["reset"], "reset")
    assert vec["reset_infos"] == ref["reset_infos"] == [{"won": 0.0}] * N_ENVS
    truncations = deaths = 0
    for t, (step_v, step_r) in enumerate(zip(vec["steps"], ref["steps"])):
        _, obs_v, rew_v, done_v, infos_v = step_v
        _, obs_r, rew_r, done_r, infos_r = step_r
        _assert_obs_equal(obs_v, obs_r, f"step {t}")
        assert rew_v.dtype == rew_r.dtype and np.array_equal(rew_v, rew_r), t
        assert np.array_equal(done_v, done_r), t
        for i, (iv, ir) in enumerate(zip(infos_v, infos_r)):
            assert set(iv) == set(ir), (t, i, set(iv) ^ set(ir))
            for key in ("won", "is_success", "TimeLimit.truncated"):
                assert iv[key] == ir[key], (t, i, key)
            np.testing.assert_array_equal(iv["agent_rewards"], ir["agent_rewards"])
            if done_v[i]:
                assert (iv["episode"]["r"], iv["episode"]["l"]) == (ir["episode"]["r"], ir["episode"]["l"])
                _assert_obs_equal(iv["terminal_observation"], ir["terminal_observation"], f"terminal {t}/{i}")
                truncations += iv["TimeLimit.truncated"]
        deaths += int(((obs_v["alive"] == 0) & ~done_v[:, None]).sum())
    ends = sum(int(s[3].sum()) for s in vec["steps"])
    assert ends >= 2 * N_ENVS and deaths > 0
    if CASES[case][1].get("max_steps"):
        assert truncations > 0


@pytest.mark.parametrize("case", range(len(CASES)), ids=[f"{n}{k or ''}" for n, k in CASES])
def test_vec_env_contract(rollouts, case):
    """terminal_observation is the ended episode's last step (the agents that acted alive, their
    masks), the obs returned with done is a fresh episode's, TimeLimit.truncated is set exactly when
    the step limit ended the episode, and ``episode`` sums the rewards of the episode."""
    _, kwargs = CASES[case]
    max_steps = kwargs.get("max_steps", 100)
    vec, _ = rollouts[case]
    n_agents = vec["reset"]["obs"].shape[1]
    returns, lengths = np.zeros(N_ENVS), np.zeros(N_ENVS, dtype=int)
    prev_alive = vec["reset"]["alive"]
    for _, obs, rewards, dones, infos in vec["steps"]:
        returns += rewards
        lengths += 1
        for i, info in enumerate(infos):
            if not dones[i]:
                assert "terminal_observation" not in info and "episode" not in info
                assert not info["TimeLimit.truncated"]
                continue
            last = info["terminal_observation"]
            np.testing.assert_array_equal(last["alive"], prev_alive[i])  # who took part in the last step
            np.testing.assert_array_equal(last["obs"][:, -n_agents:], np.eye(n_agents, dtype=np.float32))
            assert info["episode"]["l"] == lengths[i] <= max_steps
            assert info["episode"]["r"] == pytest.approx(returns[i], abs=1e-4)
            if info["TimeLimit.truncated"]:  # only the step limit truncates, never a won battle
                assert lengths[i] == max_steps and info["won"] == 0.0
            elif lengths[i] < max_steps:  # the battle was decided
                assert info["won"] == 1.0 or prev_alive[i].sum() > 0
            # the new episode: everyone alive, nobody in range yet (the teams start apart)
            assert obs["alive"][i].tolist() == [1.0] * n_agents
            assert obs["action_mask"][i, :, 5:].sum() == 0
            returns[i], lengths[i] = 0.0, 0
        prev_alive = obs["alive"]


def test_seeding_and_dead_agents():
    """One seed reproduces a run, another changes it; a dead agent's row is zero with only the no-op."""
    a, b = SMAXVecEnv("smax_3m", 2), SMAXVecEnv("smax_3m", 2)
    a.seed(5)
    b.seed(5)
    obs_a, obs_b = a.reset(), b.reset()
    _assert_obs_equal(obs_a, obs_b, "reset")
    b.seed(6)
    assert not np.array_equal(b.reset()["state"], obs_a["state"])
    b.seed(5)
    b.reset()
    noop = np.full((2, 3), 4)
    for _ in range(100):  # standing still, the allies are shot one by one
        obs_a, _, done, _ = a.step(noop)
        _assert_obs_equal(obs_a, b.step(noop)[0], "step")
        dead = (obs_a["alive"] == 0) & ~done[:, None]
        if dead.any():
            assert not obs_a["obs"][dead][:, :-3].any()
            assert obs_a["action_mask"][dead].tolist() == [[0, 0, 0, 0, 1, 0, 0, 0]] * int(dead.sum())
            break
    else:
        pytest.fail("no ally died in 100 steps of standing still")


def test_library_selection_normalisation_and_evaluation(tmp_path):
    """auto picks the jax vec env for smax_* only; it works under JointVecNormalize (ids kept) and
    evaluate_policy (Monitor-style episodes); monitor files get one row per episode."""
    assert resolve_vec_env("smax_2s3z", "auto") == "jax" and resolve_vec_env("order_game", "auto") == "dummy"
    assert resolve_vec_env("smax_3m", "dummy") == "dummy"
    with pytest.raises(ExperimentError, match="SMAX"):
        make_env("order_game", {}, 2, vec_env="jax")
    quiet = {"max_steps": 8, "enemy_shoots": False}  # every episode ends at the step limit
    venv = make_env("smax_3m", quiet, 2, seed=0, monitor_dir=tmp_path, normalize=True)
    assert isinstance(venv, JointVecNormalize) and isinstance(venv.venv, SMAXVecEnv)
    obs = venv.reset()
    assert venv.get_attr("n_agents") == [3, 3] and venv.get_attr("state_dim") == [72, 72]
    assert venv.env_is_wrapped(Monitor) == [True, True]
    for _ in range(8):
        obs, _, dones, infos = venv.step(np.full((2, 3), 4))
    assert dones.all() and all(info["TimeLimit.truncated"] for info in infos)
    np.testing.assert_array_equal(obs["obs"][..., -3:], np.broadcast_to(np.eye(3, dtype=np.float32), (2, 3, 3)))
    venv.close()
    rows = [len((tmp_path / f"{i}.monitor.csv").read_text().splitlines()) for i in range(2)]
    assert rows == [3, 3]  # header, column names, one episode

    class StopPolicy:  # the no-op for everyone
        def predict(self, obs: dict, state: Any = None, episode_start: Any = None, deterministic: bool = True):
            return np.full(obs["alive"].shape, 4), None

    venv = make_env("smax_3m", {"max_steps": 8}, 2, seed=0)
    returns, lengths = evaluate_policy(StopPolicy(), venv, n_eval_episodes=4, return_episode_rewards=True)
    assert lengths == [8, 8, 8, 8] and len(returns) == 4


def test_every_smax_map_is_registered():
    """The registry holds every map of jaxmarl's SMAX; unknown maps list them; MMM2 names the medivacs."""
    from jaxmarl.environments.smax.smax_env import MAP_NAME_TO_SCENARIO

    from envs.smax import SMAX_MAPS

    assert sorted(SMAX_MAPS) == sorted(MAP_NAME_TO_SCENARIO)
    assert {f"smax_{m}" for m in SMAX_MAPS} <= set(envs.list_envs())
    with pytest.raises(envs.UnknownEnvError, match="medivac"):
        envs.make_env("smax_MMM2")
    with pytest.raises(envs.UnknownEnvError, match="3s5z_vs_3s6z.*smacv2_20_units"):
        envs.make_env("smax_4m")
    with pytest.raises(ValueError, match="SMAX envs only"):
        SMAXVecEnv("order_game", 2)
    vec = SMAXVecEnv("smax_3s5z_vs_3s6z", 2)
    assert vec.observation_space["obs"].shape == (8, 226) and vec.action_space.nvec.tolist() == [14] * 8
