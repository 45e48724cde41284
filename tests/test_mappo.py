"""MAPPO / IPPO baseline policies (sb3_rpmat/mappo.py) with plain SB3 PPO on the joint env contract."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

from sb3_rpmat.mappo import IPPOPolicy, MAPPOPolicy

POLICIES = [MAPPOPolicy, IPPOPolicy]


N_AGENTS, N_FEATURES, N_ACTIONS, STATE_DIM = 3, 2, 4, 5


class JointStandInEnv(gym.Env):
    """A tiny joint multi-agent env following the project's contract (a stand-in for ``envs``).

    Each agent sees ``N_FEATURES`` noise features plus its one-hot id and is rewarded for the
    action ``target(i) = (i + 1) % N_ACTIONS`` (discrete) or for putting its first action dim at
    ``target(i) / N_ACTIONS`` (continuous). Discrete: action ``i % N_ACTIONS`` is unavailable to
    agent ``i``. Continuous: agent 0 has only 2 real action dims (the rest is padding). With
    ``die_at`` the last agent leaves the episode after that many steps.
    """

    def __init__(self, discrete: bool = True, episode_length: int = 4, die_at: int | None = None) -> None:
        self.discrete, self.episode_length, self.die_at = discrete, episode_length, die_at
        n, obs_dim = N_AGENTS, N_FEATURES + N_AGENTS
        self.observation_space = spaces.Dict(
            obs=spaces.Box(-1.0, 1.0, (n, obs_dim), np.float32),
            state=spaces.Box(-1.0, 1.0, (STATE_DIM,), np.float32),
            alive=spaces.Box(0, 1, (n,), np.float32),
            action_mask=spaces.Box(0, 1, (n, N_ACTIONS), np.float32),
        )
        if discrete:
            self.action_space: spaces.Space = spaces.MultiDiscrete([N_ACTIONS] * n)
            self.mask = np.ones((n, N_ACTIONS), np.float32)
            self.mask[np.arange(n), np.arange(n) % N_ACTIONS] = 0.0
        else:
            self.action_space = spaces.Box(-1.0, 1.0, (n, N_ACTIONS), np.float32)
            self.mask = np.ones((n, N_ACTIONS), np.float32)
            self.mask[0, 2:] = 0.0
        self.targets = (np.arange(n) + 1) % N_ACTIONS

    def _obs(self) -> dict[str, np.ndarray]:
        noise = self.np_random.uniform(-1, 1, (N_AGENTS, N_FEATURES)).astype(np.float32)
        obs = np.concatenate([noise, np.eye(N_AGENTS, dtype=np.float32)], axis=1)
        obs[self.alive == 0] = 0.0
        state = np.concatenate([noise[:, 0], [self.t / self.episode_length]])[:STATE_DIM]
        state = np.pad(state, (0, STATE_DIM - state.size)).astype(np.float32)
        return dict(obs=obs, state=state, alive=self.alive.copy(), action_mask=self.mask.copy())

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self.t = 0
        self.alive = np.ones(N_AGENTS, np.float32)
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        action = np.asarray(action)
        if self.discrete:
            hits = (action == self.targets).astype(np.float32)
        else:
            hits = 1.0 - np.abs(action[:, 0] - self.targets / N_ACTIONS)
        reward = float((hits * self.alive).sum() / N_AGENTS)
        self.t += 1
        if self.die_at is not None and self.t >= self.die_at:
            self.alive[-1] = 0.0
        return self._obs(), reward, self.t >= self.episode_length, False, {}


def make_policy(policy_class: type[MAPPOPolicy], discrete: bool, **kwargs) -> MAPPOPolicy:
    env = JointStandInEnv(discrete)
    return policy_class(env.observation_space, env.action_space, lambda _: 3e-4, **kwargs)


def batch_obs(discrete: bool, size: int = 8, seed: int = 0) -> dict[str, th.Tensor]:
    """``size`` observations from the stand-in env, the last agent dead in the second half."""
    env = JointStandInEnv(discrete)
    env.reset(seed=seed)
    rows = [env._obs() for _ in range(size)]
    obs = {key: th.as_tensor(np.stack([row[key] for row in rows])) for key in rows[0]}
    obs["alive"][size // 2 :, -1] = 0.0
    obs["obs"][size // 2 :, -1] = 0.0
    return obs


def test_stand_in_env_follows_gymnasium_api() -> None:
    for discrete in (True, False):
        check_env(JointStandInEnv(discrete, die_at=2), skip_render_check=True)


def test_rejects_spaces_outside_the_contract() -> None:
    env = JointStandInEnv(True)
    lr = lambda _: 3e-4  # noqa: E731
    with pytest.raises(ValueError, match="spaces.Dict"):
        MAPPOPolicy(env.observation_space["obs"], env.action_space, lr)
    without_state = spaces.Dict({k: v for k, v in env.observation_space.spaces.items() if k != "state"})
    with pytest.raises(ValueError, match="lacks \\['state'\\]"):
        MAPPOPolicy(without_state, env.action_space, lr)
    with pytest.raises(ValueError, match="n_agents=3"):
        MAPPOPolicy(env.observation_space, spaces.MultiDiscrete([N_ACTIONS] * 2), lr)
    with pytest.raises(ValueError, match="must match"):
        MAPPOPolicy(env.observation_space, spaces.MultiDiscrete([N_ACTIONS + 1] * N_AGENTS), lr)
    with pytest.raises(ValueError, match="critic must be one of"):
        MAPPOPolicy(env.observation_space, env.action_space, lr, critic="global")
    with pytest.raises(ValueError, match="gSDE"):
        PPO(MAPPOPolicy, DummyVecEnv([JointStandInEnv]), use_sde=True)


@pytest.mark.parametrize("policy_class", POLICIES)
def test_discrete_log_prob_is_sum_over_alive_agents(policy_class: type[MAPPOPolicy]) -> None:
    th.manual_seed(0)
    policy = make_policy(policy_class, discrete=True, ortho_init=False)
    obs = batch_obs(discrete=True)
    with th.no_grad():
        actions, _, log_prob = policy(obs)
        _, eval_log_prob, entropy = policy.evaluate_actions(obs, actions.float())
        logits = policy.action_head.net(policy.actor(obs["obs"]))  # (batch, n_agents, A)
    # By hand: softmax over the available actions only, dead agents left out.
    logits = logits.masked_fill(obs["action_mask"] == 0, float("-inf"))
    log_p = th.log_softmax(logits, dim=-1)
    per_agent = log_p.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
    per_agent_entropy = -(log_p.exp() * log_p.nan_to_num(neginf=0.0)).sum(-1)
    alive = obs["alive"]
    assert th.allclose(eval_log_prob, (per_agent * alive).sum(-1), atol=1e-5)
    assert th.allclose(log_prob, eval_log_prob, atol=1e-6)
    assert th.allclose(entropy, (per_agent_entropy * alive).sum(-1), atol=1e-5)


@pytest.mark.parametrize("policy_class", POLICIES)
def test_continuous_log_prob_is_sum_over_real_dims_of_alive_agents(policy_class: type[MAPPOPolicy]) -> None:
    th.manual_seed(0)
    policy = make_policy(policy_class, discrete=False, log_std_init=-0.5)
    obs = batch_obs(discrete=False)
    with th.no_grad():
        policy.log_std.copy_(th.tensor([-0.5, 0.2, -1.0, 0.3]))  # distinct per dim
        actions, _, log_prob = policy(obs)
        _, eval_log_prob, entropy = policy.evaluate_actions(obs, actions.reshape(len(actions), -1))
        mean = policy.action_head.net(policy.actor(obs["obs"]))
    normal = th.distributions.Normal(mean, policy.log_std.detach().exp())
    keep = obs["action_mask"] * obs["alive"].unsqueeze(-1)  # real dims of alive agents
    assert th.allclose(eval_log_prob, (normal.log_prob(actions) * keep).sum((1, 2)), atol=1e-4)
    assert th.allclose(log_prob, eval_log_prob, atol=1e-5)
    assert th.allclose(entropy, (normal.entropy() * keep).sum((1, 2)), atol=1e-5)
    # Padding dims are never acted on, and whatever is stored there changes nothing.
    assert th.all(actions[obs["action_mask"] == 0] == 0)
    junk = actions.clone()
    junk[obs["action_mask"] == 0] = 5.0
    with th.no_grad():
        _, junk_log_prob, _ = policy.evaluate_actions(obs, junk)
    assert th.allclose(junk_log_prob, eval_log_prob)


@pytest.mark.parametrize("discrete", [True, False])
def test_dead_agents_do_not_contribute(discrete: bool) -> None:
    th.manual_seed(0)
    policy = make_policy(MAPPOPolicy, discrete=discrete)
    obs = batch_obs(discrete=discrete)
    dead = obs["alive"] == 0  # (batch, n_agents), last agent in the second half
    with th.no_grad():
        actions = policy(obs)[0]
        _, log_prob, entropy = policy.evaluate_actions(obs, actions.reshape(len(actions), -1).float())
        other = actions.clone()
        other[dead] = 1 if discrete else 0.9  # another action for the dead agents only
        _, other_log_prob, other_entropy = policy.evaluate_actions(obs, other.reshape(len(other), -1).float())
        # Reviving the dead agent adds its (nonzero) term: the mask does remove something.
        revived = {**obs, "alive": th.ones_like(obs["alive"])}
        _, revived_log_prob, _ = policy.evaluate_actions(revived, other.reshape(len(other), -1).float())
    assert th.allclose(other_log_prob, log_prob) and th.allclose(other_entropy, entropy)
    assert th.all(revived_log_prob[dead.any(-1)] < log_prob[dead.any(-1)] - 1e-3)


def test_masked_actions_are_never_sampled_and_have_no_probability() -> None:
    th.manual_seed(0)
    policy = make_policy(MAPPOPolicy, discrete=True)
    with th.no_grad():  # a large action head so that masked actions would be likely if not masked
        policy.action_head.net.weight.normal_(0.0, 3.0)
    obs = batch_obs(discrete=True, size=4)
    obs = {key: value.repeat(500, *[1] * (value.dim() - 1)) for key, value in obs.items()}
    with th.no_grad():
        actions = policy(obs)[0]  # (2000, n_agents)
        dist = policy.agent_distribution(obs)
    available = obs["action_mask"].gather(-1, actions.unsqueeze(-1)).squeeze(-1)
    assert th.all(available == 1)
    probs = dist.logits.exp()
    assert th.all(probs[obs["action_mask"] == 0] == 0)
    assert th.allclose(probs.sum(-1), th.ones(probs.shape[:-1]))
    assert len(th.unique(actions)) == N_ACTIONS  # all actions are available to some agent and get sampled


@pytest.mark.parametrize("discrete", [True, False])
@pytest.mark.parametrize("policy_class", POLICIES)
def test_shared_actor_is_equivariant_to_agent_permutation(
    policy_class: type[MAPPOPolicy], discrete: bool
) -> None:
    th.manual_seed(0)
    policy = make_policy(policy_class, discrete=discrete)
    with th.no_grad():
        policy.action_head.net.weight.normal_(0.0, 1.0)  # make the actions depend on the inputs
    obs = batch_obs(discrete=discrete)
    perm = th.tensor([2, 0, 1])
    # Agent rows move whole (features, one-hot id, mask, alive); the state stays.
    permuted = {key: (value if key == "state" else value[:, perm]) for key, value in obs.items()}
    with th.no_grad():
        actions = policy._predict(obs, deterministic=True)
        permuted_actions = policy._predict(permuted, deterministic=True)
        values, permuted_values = policy.predict_values(obs), policy.predict_values(permuted)
    assert th.allclose(permuted_actions, actions[:, perm])
    assert not th.allclose(actions[:, 0], actions[:, 1])  # agents do act differently
    assert th.allclose(values, permuted_values, atol=1e-6)  # the team value ignores agent order


@pytest.mark.parametrize("policy_class", POLICIES)
def test_critic_input(policy_class: type[MAPPOPolicy]) -> None:
    th.manual_seed(0)
    policy = make_policy(policy_class, discrete=True)
    obs = batch_obs(discrete=True)
    new_state = {**obs, "state": obs["state"] + 1.0}
    new_obs = {**obs, "obs": obs["obs"] + 1.0}
    dead_changed = {**obs, "obs": obs["obs"].clone()}
    dead_changed["obs"][obs["alive"] == 0] = 3.0
    with th.no_grad():
        values = policy.predict_values(obs)
        by_state, by_obs = policy.predict_values(new_state), policy.predict_values(new_obs)
        by_dead = policy.predict_values(dead_changed)
    central = policy.critic == "central"
    assert values.shape == (len(values), 1)
    assert th.allclose(by_state, values) != central  # the central critic reads the state only
    assert th.allclose(by_obs, values) == central  # the local critic reads the obs only
    assert th.allclose(by_dead, values)  # IPPO averages over alive agents only
    if not central:
        local = policy.value_net(policy.value_mlp(obs["obs"])).squeeze(-1)
        expected = (local * obs["alive"]).sum(-1, keepdim=True) / obs["alive"].sum(-1, keepdim=True)
        assert th.allclose(values, expected.detach(), atol=1e-6)


def sample_obs(env: gym.Env, n: int = 6) -> dict[str, np.ndarray]:
    """``n`` observations of ``env`` under random actions, stacked as a batch."""
    env.action_space.seed(1)
    rows = [env.reset(seed=1)[0]]
    while len(rows) < n:
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        rows.append(env.reset()[0] if terminated or truncated else obs)
    return {key: np.stack([row[key] for row in rows]) for key in rows[0]}


def real_env(name: str, **kwargs):
    """A factory for a registered project env, or a skip when the env's optional extra is missing (a core
    env that cannot be built fails the test)."""

    def make() -> gym.Env:
        envs = pytest.importorskip("envs")
        try:
            return envs.make_env(name, **kwargs)
        except envs.MissingExtraError as exc:
            pytest.skip(f"{name}: {exc}")

    return make


ENV_FACTORIES = {
    "standin_discrete": lambda: JointStandInEnv(True, die_at=2),
    "standin_box": lambda: JointStandInEnv(False, die_at=2),
    "order_game": real_env("order_game", n_agents=2, n_symbols=4, episode_length=4),
    "spread": real_env("spread"),
    "ant8x1": real_env("ant8x1"),
}


@pytest.mark.parametrize("env_name", list(ENV_FACTORIES))
@pytest.mark.parametrize("policy_class", POLICIES)
def test_ppo_learn_save_load(tmp_path, policy_class: type[MAPPOPolicy], env_name: str) -> None:
    make = ENV_FACTORIES[env_name]
    obs = sample_obs(make())
    env = DummyVecEnv([make] * 2)
    model = PPO(policy_class, env, n_steps=32, batch_size=32, n_epochs=2, seed=0, device="cpu")
    model.learn(128)
    actions, _ = model.predict(obs, deterministic=True)
    assert actions.shape == (len(actions), *env.action_space.shape)
    assert all(env.action_space.contains(action) for action in actions)
    model.save(tmp_path / "model.zip")
    loaded = PPO.load(tmp_path / "model.zip", env=env, device="cpu")
    assert type(loaded.policy) is policy_class and loaded.policy.critic == model.policy.critic
    for (name, before), after in zip(model.policy.state_dict().items(), loaded.policy.state_dict().values()):
        assert th.equal(before, after), name
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], actions)
    loaded.learn(64)  # training goes on after loading


def test_subproc_vec_normalize_round_trip(tmp_path) -> None:
    env = VecNormalize(
        SubprocVecEnv([lambda: JointStandInEnv(False)] * 2, start_method="fork"),
        norm_obs_keys=["obs", "state"],
    )
    model = PPO(MAPPOPolicy, env, n_steps=16, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(64)
    model.save(tmp_path / "model.zip")
    env.save(str(tmp_path / "vecnormalize.pkl"))
    raw = sample_obs(JointStandInEnv(False))
    expected = model.predict(env.normalize_obs(raw), deterministic=True)[0]
    env.close()

    eval_env = VecNormalize.load(
        str(tmp_path / "vecnormalize.pkl"), DummyVecEnv([lambda: JointStandInEnv(False)])
    )
    loaded = PPO.load(tmp_path / "model.zip", device="cpu")
    np.testing.assert_array_equal(
        loaded.predict(eval_env.normalize_obs(raw), deterministic=True)[0], expected
    )
    normalized = eval_env.normalize_obs(raw)
    np.testing.assert_array_equal(normalized["action_mask"], raw["action_mask"])  # masks are not normalized


def evaluate_hits(model: PPO, episodes: int = 20) -> float:
    """Mean fraction of agents picking their target action (deterministic policy)."""
    env = JointStandInEnv(True)
    total = 0.0
    for episode in range(episodes):
        obs, _ = env.reset(seed=100 + episode)
        done = False
        while not done:
            obs, reward, done, _, _ = env.step(model.predict(obs, deterministic=True)[0])
            total += reward / env.episode_length
    return total / episodes


@pytest.mark.parametrize("policy_class", POLICIES)
def test_learns_agent_dependent_actions(policy_class: type[MAPPOPolicy]) -> None:
    env = DummyVecEnv([lambda: JointStandInEnv(True)] * 4)
    model = PPO(
        policy_class, env, n_steps=32, batch_size=64, n_epochs=4, learning_rate=3e-3, seed=0, device="cpu"
    )
    before = evaluate_hits(model)
    model.learn(3000)
    after = evaluate_hits(model)
    assert before < 0.5 and after > 0.95, (before, after)
