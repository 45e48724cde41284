"""The env registry and the PettingZoo -> joint Gymnasium conversion (envs/)."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env as gym_check_env
from pettingzoo import ParallelEnv
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import envs
from envs import JointEnv, MissingExtraError, UnknownEnvError, make_env
from envs import registry as registry_mod

REQUIRED = [
    "ant8x1",
    "ant4x2",
    "ant2x4",
    "halfcheetah6x1",
    "halfcheetah2x3",
    "spread",
    "order_game",
    "grf_3v1",
    "grf_counterattack_easy",
    "grf_pass_shoot",
    "smax_3s5z_vs_3s6z",
    "smax_3m",
    "smax_2s3z",
]


def make_or_skip(name: str, **kwargs: Any) -> JointEnv:
    """Build a registered env, skipping only an extra's env whose extra is not installed (never a core env)."""
    try:
        return make_env(name, **kwargs)
    except MissingExtraError as exc:
        if envs.get_entry(name).extra is None:
            raise
        pytest.skip(str(exc))


def check_both(env: gymnasium.Env) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gym_check_env(env, skip_render_check=True)
        sb3_check_env(env, warn=False)


# ----------------------------------------------------------------------------- a tiny env
class ToyEnv(ParallelEnv):
    """Deterministic env with heterogeneous agents.

    Agents a, b, c observe 2, 4 and 3 values: ``100 * (i + 1) + t + arange(d) / 10``; b's
    observation is a Dict carrying an action mask. Actions: Discrete(2, 4, 3) or Box(1, 3, 2).
    Agent c terminates at step ``c_dies``; everyone truncates at step ``length``. Rewards are
    ``i + 1`` (or 1 for all with ``shared``). a's infos carry an action mask, all infos ``score``.
    """

    metadata = {"name": "toy_v0", "render_modes": []}

    def __init__(
        self,
        discrete: bool = True,
        shared: bool = False,
        c_dies: int = 2,
        length: int = 5,
        nan_at: tuple[str, int] | None = None,
        all_terminate_at: int | None = None,
    ) -> None:
        self.discrete, self.shared, self.c_dies, self.length = discrete, shared, c_dies, length
        self.nan_at, self.all_terminate_at = nan_at, all_terminate_at
        self.possible_agents = ["a", "b", "c"]
        self.agents: list[str] = []
        self.obs_sizes = {"a": 2, "b": 4, "c": 3}
        box = {a: spaces.Box(-1e3, 1e3, (d,), dtype=np.float32) for a, d in self.obs_sizes.items()}
        if discrete:
            self.action_spaces = {"a": spaces.Discrete(2), "b": spaces.Discrete(4), "c": spaces.Discrete(3)}
            box["b"] = spaces.Dict({"observation": box["b"], "action_mask": spaces.Box(0, 1, (4,), dtype=np.int8)})
        else:
            self.action_spaces = {
                "a": spaces.Box(-2.0, 2.0, (1,), dtype=np.float32),
                "b": spaces.Box(-1.0, 0.5, (3,), dtype=np.float32),
                "c": spaces.Box(-3.0, 3.0, (2,), dtype=np.float32),
            }
        self.observation_spaces = box
        self.received: list[dict[str, Any]] = []
        self.t = 0

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def _obs(self, agent: str) -> Any:
        i, d = self.possible_agents.index(agent), self.obs_sizes[agent]
        o = (100.0 * (i + 1) + self.t + np.arange(d) / 10).astype(np.float32)
        if self.nan_at == (agent, self.t):
            o[0] = np.nan
        if self.discrete and agent == "b":
            return {"observation": o, "action_mask": np.array([0, 1, 1, 0], dtype=np.int8)}
        return o

    def _infos(self) -> dict[str, dict[str, Any]]:
        infos: dict[str, dict[str, Any]] = {a: {"score": self.t} for a in self.agents}
        if self.discrete and "a" in infos:
            infos["a"]["action_mask"] = np.array([0, 1], dtype=np.int8)
        return infos

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self.t = 0
        self.agents = list(self.possible_agents)
        self.received = []
        return {a: self._obs(a) for a in self.agents}, self._infos()

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        assert set(actions) == set(self.agents), (actions, self.agents)
        self.received.append(actions)
        self.t += 1
        live = list(self.agents)
        obs = {a: self._obs(a) for a in live}
        rewards = {a: 1.0 if self.shared else float(self.possible_agents.index(a) + 1) for a in live}
        everyone_ends = self.all_terminate_at == self.t
        terms = {a: everyone_ends or (a == "c" and self.t == self.c_dies) for a in live}
        truncs = {a: self.t >= self.length and not terms[a] for a in live}
        infos = self._infos()
        self.agents = [a for a in live if not (terms[a] or truncs[a])]
        return obs, rewards, terms, truncs, infos


# ----------------------------------------------------------------------------- registry
def test_registry_lists_required_names() -> None:
    names = envs.list_envs()
    assert set(REQUIRED) <= set(names)
    assert names[0] == envs.DEFAULT_ENV == "ant8x1"


def _marks(name: str) -> list[pytest.MarkDecorator]:
    if name.startswith("grf_"):
        return [pytest.mark.football]
    if name.startswith("smax_"):  # each map compiles its own JAX functions (5-10 s)
        return [pytest.mark.smax] + ([] if name == "smax_3m" else [pytest.mark.slow])
    return []


@pytest.mark.parametrize("name", [pytest.param(n, marks=_marks(n)) for n in REQUIRED])
def test_env_checkers_pass(name: str) -> None:
    env = make_or_skip(name)
    assert isinstance(env, JointEnv)
    assert set(env.observation_space.spaces) == {"obs", "state", "alive", "action_mask"}
    check_both(env)
    env.close()


def test_unknown_name_lists_registered() -> None:
    with pytest.raises(KeyError) as info:
        make_env("ant9x1")
    assert isinstance(info.value, ValueError) and isinstance(info.value, UnknownEnvError)
    assert "ant9x1" in str(info.value) and "ant8x1" in str(info.value) and "order_game" in str(info.value)


@pytest.mark.parametrize(
    "name, accepted", [("order_game", "n_symbols"), ("ant8x1", "agent_obsk"), ("spread", "max_cycles")]
)
def test_bad_keyword_names_it_and_the_accepted_ones(name: str, accepted: str) -> None:
    with pytest.raises(TypeError, match="bogus") as info:
        make_env(name, bogus=1)
    assert accepted in str(info.value)


def test_kwargs_pass_through() -> None:
    env = make_env("spread", max_cycles=3)
    env.reset(seed=0)
    for _ in range(2):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        assert not (term or trunc)
    _, _, term, trunc, _ = env.step(env.action_space.sample())
    assert trunc and not term
    ant0 = make_env("ant8x1", agent_obsk=0)
    ant1 = make_env("ant8x1")
    assert sum(ant0.obs_dims) < sum(ant1.obs_dims)
    assert make_env("order_game", team_reward="sum", n_agents=2).team_reward == "sum"
    with pytest.raises(ValueError, match="team_reward"):
        make_env("order_game", team_reward="max")


def test_missing_extra_names_the_install_command() -> None:
    envs.register_env("_test_missing", "envs._no_such_module:make", extra="football")
    try:
        with pytest.raises(MissingExtraError, match=r"pip install -e \.\[football\]"):
            make_env("_test_missing")
    finally:
        del registry_mod._REGISTRY["_test_missing"]
    envs.register_env("_test_broken_core", "envs._no_such_module:make")
    try:  # a core env whose import fails is a broken install, not a missing extra
        with pytest.raises(envs.EnvBuildError, match="could not be built.*make install") as info:
            make_env("_test_broken_core")
        assert not isinstance(info.value, MissingExtraError) and "optional" not in str(info.value)
    finally:
        del registry_mod._REGISTRY["_test_broken_core"]
    for name, extra in (("grf_3v1", "football"), ("smax_3m", "smax")):
        try:
            make_env(name).close()
        except MissingExtraError as exc:
            assert f".[{extra}]" in str(exc)


def test_register_env_validates_and_lazy_string_factory() -> None:
    with pytest.raises(ValueError, match="already registered"):
        envs.register_env("order_game", lambda: None)
    with pytest.raises(ValueError, match="module:function"):
        envs.register_env("_bad", "envs.order_game.make_order_game")
    envs.register_env("_toy", f"{__name__}:ToyEnv", kwargs={"discrete": False})
    try:
        env = make_env("_toy", c_dies=3)
        assert not env.discrete and env.par_env.c_dies == 3
    finally:
        del registry_mod._REGISTRY["_toy"]


def test_factory_returning_a_joint_env_is_configured() -> None:
    envs.register_env("_joint", lambda: JointEnv(ToyEnv(discrete=False)))
    try:
        env = make_env("_joint", team_reward="sum", check_finite=False)
        assert env.team_reward == "sum" and env.check_finite is False
        env.reset()
        assert env.step(np.zeros((3, 3), dtype=np.float32))[1] == pytest.approx(6.0)
    finally:
        del registry_mod._REGISTRY["_joint"]


def test_gymnasium_id() -> None:
    env = gymnasium.make("rpmat/order_game-v0", n_agents=2)
    obs, _ = env.reset(seed=0)
    assert obs["obs"].shape == (2, 4 + 1 + 2)


# ----------------------------------------------------------------------------- ant8x1 layout
def test_ant8x1_padding_ids_and_raw_equality() -> None:
    from envs.mamujoco import make_mamujoco

    env = make_env("ant8x1", standardize_obs=False)  # raw observations (MAT's z-scoring: tested below)
    raw = make_mamujoco("Ant", "8x1", fast=False)  # gymnasium-robotics' own env
    assert env.n_agents == 8 and env.obs_dims == [29, 32] * 4 and env.act_dims == [1] * 8
    assert env.observation_space["obs"].shape == (8, 32 + 8)
    assert env.observation_space["state"].shape == (105,)
    assert env.action_space.shape == (8, 1)
    obs, _ = env.reset(seed=5)
    raw_obs, _ = raw.reset(seed=5)
    rng = np.random.default_rng(0)
    for _ in range(4):
        o = obs["obs"]
        for i, agent in enumerate(env.agents):
            d = env.obs_dims[i]
            np.testing.assert_allclose(o[i, :d], raw_obs[agent].astype(np.float32))
            assert np.all(o[i, d:32] == 0.0)
            np.testing.assert_array_equal(o[i, 32:], np.eye(8, dtype=np.float32)[i])
        np.testing.assert_allclose(obs["state"], raw.state().astype(np.float32))
        assert np.all(obs["alive"] == 1.0) and np.all(obs["action_mask"] == 1.0)
        action = rng.uniform(-1, 1, (8, 1)).astype(np.float32)
        obs, r, _, _, info = env.step(action)
        raw_obs, raw_r, _, _, _ = raw.step({a: action[i] for i, a in enumerate(env.agents)})
        assert r == raw_r["agent_0"]  # shared reward
        np.testing.assert_allclose(info["agent_rewards"], [raw_r["agent_0"]] * 8)
        assert "x_position" in info  # env-level info kept
    env.close()
    raw.close()


@pytest.mark.parametrize(
    "name, kwargs",
    [
        ("ant8x1", {}),
        ("ant8x1", {"agent_obsk": 2}),
        ("ant4x2", {}),
        ("ant2x4", {"agent_obsk": 0}),
        ("halfcheetah6x1", {}),
        ("halfcheetah2x3", {}),
        ("ant4x2", {"contact_force_range": (-3.0, 3.0)}),  # env options: upstream obs path
    ],
)
def test_fast_mamujoco_matches_upstream(name: str, kwargs: dict) -> None:
    """The registry's MaMuJoCo env (state and local obs reused/sliced) equals upstream's."""
    from envs.mamujoco import make_mamujoco

    entry = envs.get_entry(name)
    fast = make_mamujoco(**{**entry.kwargs, **kwargs})
    slow = make_mamujoco(**{**entry.kwargs, **kwargs}, fast=False)
    assert fast._obs_index is None if kwargs.get("contact_force_range") else fast._obs_index is not None
    o_fast, _ = fast.reset(seed=3)
    o_slow, _ = slow.reset(seed=3)
    rng = np.random.default_rng(1)
    for t in range(60):
        for a in slow.possible_agents:
            np.testing.assert_array_equal(o_fast[a], o_slow[a], err_msg=f"{a} step {t}")
        np.testing.assert_array_equal(fast.state(), slow.state())
        acts = {a: rng.uniform(-1, 1, slow.action_space(a).shape).astype(np.float32) for a in slow.agents}
        global_fast = fast.map_local_actions_to_global_action(acts)  # one index array against upstream's loop
        np.testing.assert_array_equal(global_fast, slow.map_local_actions_to_global_action(acts))
        assert global_fast.dtype == np.float64 and fast._act_dest is not None
        o_fast, r_fast, *_ = fast.step(acts)
        o_slow, r_slow, *_ = slow.step(acts)
        assert r_fast == r_slow


# ----------------------------------------------------------------------------- heterogeneous agents
def test_heterogeneous_continuous_layout_and_death() -> None:
    par = ToyEnv(discrete=False)
    env = JointEnv(par)
    assert env.obs_dims == [2, 4, 3] and env.act_dims == [1, 3, 2] and not env.discrete
    assert env.observation_space["obs"].shape == (3, 4 + 3)
    assert env.observation_space["state"].shape == (12,)  # no state(): padded obs concatenated
    box = env.action_space
    assert box.shape == (3, 3)
    np.testing.assert_array_equal(box.low, [[-2, -1, -1], [-1, -1, -1], [-3, -3, -1]])
    np.testing.assert_array_equal(box.high, [[2, 1, 1], [0.5, 0.5, 0.5], [3, 3, 1]])
    expected_mask = np.array([[1, 0, 0], [1, 1, 1], [1, 1, 0]], dtype=np.float32)

    obs, info = env.reset(seed=0)
    assert info == {"score": 0}
    o = obs["obs"]
    np.testing.assert_allclose(o[0, :4], [100, 100.1, 0, 0])
    np.testing.assert_allclose(o[1, :4], [200, 200.1, 200.2, 200.3])
    np.testing.assert_allclose(o[2, :4], [300, 300.1, 300.2, 0])
    np.testing.assert_array_equal(o[:, 4:], np.eye(3))
    np.testing.assert_allclose(obs["state"], o[:, :4].reshape(-1))
    np.testing.assert_array_equal(obs["action_mask"], expected_mask)

    action = np.arange(9, dtype=np.float32).reshape(3, 3) / 10
    obs, r, term, trunc, info = env.step(action)
    got = par.received[-1]
    np.testing.assert_allclose(got["a"], [0.0])
    np.testing.assert_allclose(got["b"], [0.3, 0.4, 0.5])
    np.testing.assert_allclose(got["c"], [0.6, 0.7])  # padded dim dropped
    assert r == pytest.approx(2.0) and info["score"] == 1  # mean of 1, 2, 3
    np.testing.assert_allclose(info["agent_rewards"], [1, 2, 3])

    obs, r, term, trunc, info = env.step(action)  # c terminates here
    assert not (term or trunc)
    np.testing.assert_array_equal(obs["alive"], [1, 1, 0])
    assert np.all(obs["obs"][2, :4] == 0) and obs["obs"][2, 6] == 1  # zero obs, id kept
    np.testing.assert_array_equal(obs["action_mask"], expected_mask)
    env.step(action)
    assert set(par.received[-1]) == {"a", "b"}  # a dead agent's action is not sent
    _, r, _, _, info = env.step(action)
    np.testing.assert_allclose(info["agent_rewards"], [1, 2, 0])
    assert r == pytest.approx(1.5)
    obs, _, term, trunc, _ = env.step(action)
    assert trunc is True and term is False
    np.testing.assert_array_equal(obs["alive"], [1, 1, 0])  # final obs kept for bootstrapping
    with pytest.raises(RuntimeError, match="reset"):
        env.step(action)


def test_heterogeneous_discrete_masks_noop_and_invalid_actions() -> None:
    par = ToyEnv(discrete=True)
    env = JointEnv(par, noop_action=[0, 0, 2])
    assert env.act_dims == [2, 4, 3] and env.action_space.nvec.tolist() == [4, 4, 4]
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(
        obs["action_mask"], [[0, 1, 0, 0], [0, 1, 1, 0], [1, 1, 1, 0]]
    )  # a: from infos, b: from its Dict obs, c: all of its own actions
    np.testing.assert_allclose(obs["obs"][1, :4], [200, 200.1, 200.2, 200.3])  # Dict obs unpacked
    env.step(np.array([1, 2, 2]))
    assert par.received[-1] == {"a": 1, "b": 2, "c": 2}
    env.step(np.array([3, 1, 1]))  # 3 is outside a's Discrete(2): its no-op is sent
    assert par.received[-1]["a"] == 0
    obs, _, _, _, _ = env.step(np.array([1, 1, 1]))
    np.testing.assert_array_equal(obs["action_mask"][2], [0, 0, 1, 0])  # dead: only the no-op
    np.testing.assert_array_equal(obs["alive"], [1, 1, 0])
    with pytest.raises(ValueError, match="outside"):
        env.step(np.array([4, 0, 0]))  # outside MultiDiscrete itself
    strict = JointEnv(ToyEnv(discrete=True), invalid_action="raise")
    strict.reset()
    with pytest.raises(ValueError, match="'a'.*Discrete\\(2\\)"):
        strict.step(np.array([2, 0, 0]))
    with pytest.raises(ValueError, match="outside its Discrete"):
        JointEnv(ToyEnv(discrete=True), noop_action=3)


@pytest.mark.parametrize("discrete", [True, False])
def test_toy_env_passes_checkers(discrete: bool) -> None:
    check_both(JointEnv(ToyEnv(discrete=discrete)))


def test_team_reward_modes_and_termination() -> None:
    mean = JointEnv(ToyEnv(discrete=False), team_reward="mean")
    total = JointEnv(ToyEnv(discrete=False), team_reward="sum")
    for env in (mean, total):
        env.reset()
    zero = np.zeros((3, 3), dtype=np.float32)
    assert mean.step(zero)[1] == pytest.approx(2.0) and total.step(zero)[1] == pytest.approx(6.0)
    shared_sum = JointEnv(ToyEnv(discrete=False, shared=True), team_reward="sum")
    shared_sum.reset()
    assert shared_sum.step(zero)[1] == 1.0  # a shared reward is not multiplied by n
    ends = JointEnv(ToyEnv(discrete=False, all_terminate_at=1))
    ends.reset()
    _, _, term, trunc, _ = ends.step(zero)
    assert term is True and trunc is False


def test_nan_observation_names_agent_and_step() -> None:
    env = JointEnv(ToyEnv(discrete=False, nan_at=("b", 3)))
    env.reset()
    zero = np.zeros((3, 3), dtype=np.float32)
    env.step(zero)
    env.step(zero)
    with pytest.raises(ValueError, match=r"'b'.*step 3"):
        env.step(zero)
    lax = JointEnv(ToyEnv(discrete=False, nan_at=("b", 1)), check_finite=False)
    lax.reset()
    assert np.isnan(lax.step(zero)[0]["obs"][1, 0])


@pytest.mark.filterwarnings("ignore:The base environment")
def test_rejects_aec_env_and_mixed_spaces() -> None:
    from pettingzoo.utils.conversions import parallel_to_aec

    with pytest.raises(TypeError, match="aec_to_parallel"):
        JointEnv(parallel_to_aec(ToyEnv()))
    mixed = ToyEnv(discrete=False)
    mixed.action_spaces["a"] = spaces.Discrete(2)
    with pytest.raises(ValueError, match="all-Discrete"):
        JointEnv(mixed)


# ----------------------------------------------------------------------------- seeding
@pytest.mark.parametrize("name, steps", [("spread", 30), ("ant8x1", 20), ("order_game", 20)])
def test_seed_reproduces_trajectory(name: str, steps: int) -> None:
    def rollout(seed: int) -> list[np.ndarray]:
        env = make_env(name)
        obs, _ = env.reset(seed=seed)
        out = [obs["obs"], obs["state"]]
        for _ in range(steps):
            obs, r, term, trunc, _ = env.step(env.action_space.sample())
            out += [obs["obs"], np.array([r])]
            if term or trunc:
                obs, _ = env.reset()
        return out

    a, b, c = rollout(1), rollout(1), rollout(2)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


# ----------------------------------------------------------------------------- rendering
def test_mujoco_rgb_array_headless() -> None:
    code = (
        "import envs\n"
        "env = envs.make_env('halfcheetah2x3', render_mode='rgb_array')\n"
        "env.reset(seed=0)\n"
        "img = env.render()\n"
        "assert img.ndim == 3 and img.shape[2] == 3 and img.dtype.name == 'uint8' and img.std() > 0, img.shape\n"
        "print('ok', img.shape)\n"
    )
    env = dict(os.environ, MUJOCO_GL="egl")
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "ok" in res.stdout, res.stderr[-2000:]


def test_spread_takes_the_newest_simple_spread_and_names_what_broke(monkeypatch: pytest.MonkeyPatch) -> None:
    """mpe2 1.2 has simple_spread_v4, 1.0-1.1 only v3: either works, and neither says what broke."""
    import sys
    import types

    from envs import mpe

    real = mpe.spread_module()
    assert real.__name__.rsplit(".", 1)[-1] in mpe.SPREAD_VERSIONS
    fake_v3 = types.ModuleType("mpe2.simple_spread_v3")
    fake_v3.parallel_env = real.parallel_env  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "mpe2.simple_spread_v4", None)  # as on mpe2 1.1: no v4
    monkeypatch.setitem(sys.modules, "mpe2.simple_spread_v3", fake_v3)
    assert mpe.spread_module() is fake_v3
    env = make_env("spread")
    assert env.n_agents == 3 and env.discrete
    env.close()
    monkeypatch.setitem(sys.modules, "mpe2.simple_spread_v3", None)  # neither: a broken core env
    with pytest.raises(envs.EnvBuildError, match=r"mpe2 .* has none of simple_spread_v4, simple_spread_v3"):
        make_env("spread")


def test_mamujoco_observations_are_standardized_per_agent_as_mat_does() -> None:
    """MaMuJoCo entries z-score each agent's real local entries; ids stay one-hot, padding 0, state raw."""
    env = make_env("ant8x1")
    raw = make_env("ant8x1", standardize_obs=False)
    obs, _ = env.reset(seed=3)
    raw_obs, _ = raw.reset(seed=3)
    assert env.standardize_obs and not raw.standardize_obs
    for i, d in enumerate(env.obs_dims):
        x, r = obs["obs"][i, :d], raw_obs["obs"][i, :d]
        np.testing.assert_allclose([x.mean(), x.std()], [0.0, 1.0], atol=1e-5)
        np.testing.assert_allclose(x, (r - r.mean()) / r.std(), rtol=1e-5, atol=1e-5)
        assert np.all(obs["obs"][i, d : env.max_local] == 0.0)
    np.testing.assert_array_equal(obs["obs"][:, env.max_local :], np.eye(env.n_agents, dtype=np.float32))
    np.testing.assert_array_equal(obs["state"], raw_obs["state"])
    assert make_env("halfcheetah6x1").obs_dims == [7] * 6  # agent_obsk 0: own joint only, as MAT ran it
    env.close()
    raw.close()
    with pytest.raises(ValueError, match="joint keywords"):
        envs.register_env("_bad_joint", "envs.order_game:make_order_game", joint={"standardise": True})


@pytest.mark.parametrize("dims,dead", [
    ([29, 32, 29, 32, 1, 29, 32, 7], 0.25),  # mixed local sizes, groups not adjacent (Ant's hips 29, ankles 32)
    ([27] * 8, 0.25),  # one adjacent group (a slice), some agents gone
    ([27] * 8, 0.0),  # every agent in: the group is z-scored without the mask
])
def test_standardize_rows_equals_the_per_agent_formula(dims: list[int], dead: float) -> None:
    """The vectorised z-scoring gives the per-agent loop's float32 numbers exactly, batched or not,
    leaving dead rows, padding and ids alone."""
    from envs.joint import standardize_rows

    def per_agent(obs: np.ndarray, dims: list[int], alive: np.ndarray) -> np.ndarray:
        obs = obs.copy()
        for i, d in enumerate(dims):
            if alive[i] and d > 1:
                x = obs[i, :d]
                obs[i, :d] = (x - x.mean()) / max(float(x.std()), 1e-8)
        return obs

    rng = np.random.default_rng(0)
    batch = (rng.normal(size=(16, 8, 40)) * rng.uniform(0.01, 30.0, size=(16, 8, 1))).astype(np.float32)
    batch[3, 2, :29] = 1.5  # a constant row: std 0, divided by 1e-8
    alive = rng.random((16, 8)) >= dead
    out = standardize_rows(batch, dims, alive)
    for b in range(16):
        expected = per_agent(batch[b], dims, alive[b])
        np.testing.assert_array_equal(standardize_rows(batch[b], dims, alive[b]), expected)
        np.testing.assert_array_equal(out[b], expected)
    assert out.dtype == np.float32 and not np.array_equal(out, batch)


@pytest.mark.parametrize("scenario,conf", [("HalfCheetah", "6x1"), ("Ant", "8x1")])
def test_rendering_follows_the_body(scenario, conf):
    """Videos use the model's ``track`` camera: 30 m down the x axis the body is still in the picture,
    where the free camera (``camera_id=-1``) shows only the floor."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    from envs.mamujoco import make_mamujoco

    def body_pixels(**kwargs) -> int:
        env = make_mamujoco(scenario, conf, agent_obsk=0, render_mode="rgb_array", **kwargs)
        try:
            env.reset(seed=0)
            env.render()  # the camera is placed at the first frame
            inner = env.single_agent_env.unwrapped
            inner.data.qpos[0] += 30.0  # far down the track
            mujoco.mj_forward(inner.model, inner.data)
            frame = env.render().astype(int)
        finally:
            env.close()
        # the bodies are orange / brown, the floor black and pale green
        return int(((frame[..., 0] - frame[..., 2]) > 60).sum())

    try:
        free = body_pixels(camera_id=-1)
    except Exception as exc:  # no EGL here; a failure of the track camera itself is not skipped
        pytest.skip(f"headless rendering unavailable: {exc}")
    assert free < 50
    assert body_pixels() > 500


def test_import_quietly_drops_only_the_published_notice(tmp_path, monkeypatch, capsys) -> None:
    from envs.notices import import_quietly

    (tmp_path / "noisy_pkg.py").write_text(
        "import sys\nprint('NOTICE: old package', file=sys.stderr)\nprint('a real warning', file=sys.stderr)\n"
    )
    broken = "import sys\nprint('why it broke', file=sys.stderr)\nraise ImportError('x')\n"
    (tmp_path / "broken_pkg.py").write_text(broken)
    monkeypatch.syspath_prepend(str(tmp_path))
    module = import_quietly("noisy_pkg", lambda m: "NOTICE: old package")
    assert module.__name__ == "noisy_pkg"
    assert capsys.readouterr().err == "a real warning\n"
    with pytest.raises(ImportError):
        import_quietly("broken_pkg", lambda m: None)
    assert "why it broke" in capsys.readouterr().err


def test_importing_the_package_prints_no_third_party_notice() -> None:
    """gym's 'unmaintained' notice (football extra) and gymnasium-robotics' Adroit notice are dropped."""
    code = "import sb3_rpmat, stable_baselines3, envs.mamujoco, gymnasium_robotics"
    err = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stderr
    assert "unmaintained" not in err and "AdroitHand" not in err, err


def test_mujoco_asset_warning_is_dropped_while_building_and_others_pass() -> None:
    """HalfCheetah's XML makes MuJoCo warn about ``settotalmass`` once per model; only that is dropped."""
    import mujoco

    from envs.notices import mujoco_warnings_dropped

    xml = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets" / "half_cheetah.xml"
    seen: list[str] = []
    mujoco.set_mju_user_warning(seen.append)
    try:
        mujoco.MjModel.from_xml_path(str(xml))
        assert any("settotalmass" in m for m in seen), "MuJoCo no longer warns: the filter can go"
        seen.clear()
        with mujoco_warnings_dropped():
            mujoco.MjModel.from_xml_path(str(xml))
            mujoco.get_mju_user_warning()("another warning")
        assert seen == ["another warning"]
        envs.make_env("halfcheetah6x1").close()
        assert seen == ["another warning"]  # the registry's build is inside the filter
        assert mujoco.get_mju_user_warning() is not None  # the handler set before is back
    finally:
        mujoco.set_mju_user_warning(None)
