"""Google Research Football academy scenarios as a PettingZoo :class:`~pettingzoo.ParallelEnv`.

``gfootball`` 2.10.2 speaks the old ``gym`` (0.25) API; this module adapts it and keeps ``gym``
isolated: ``gfootball`` and ``gym`` are imported only when an environment is built, never by
``import envs``. Install the extra with ``scripts/install_football.sh`` (Debian packages, then
a C++ build cached as a wheel).

Scenarios of the RPMAT paper (registry name, gfootball level, controlled players):

- ``grf_3v1``: ``academy_3_vs_1_with_keeper``, 3 players;
- ``grf_counterattack_easy``: ``academy_counterattack_easy``, 4 players;
- ``grf_pass_shoot``: ``academy_pass_and_shoot_with_keeper``, 2 players.

Each controlled player is an agent (``player_0`` ...) with the ``simple115v2`` observation
(115 floats, the same global picture for all, except the one-hot of the active player) and
``Discrete(19)`` actions (gfootball's default action set; 0 is idle, :attr:`noop_action`). No
action is ever unavailable, so no ``action_mask`` is given. Rewards are gfootball's per player
(``"scoring,checkpoints"`` by default: +1 per goal, +0.1 per checkpoint zone reached with the
ball, see gfootball's ``CheckpointRewardWrapper``).

Episodes end on a goal, when the ball goes out of play, when the opponents win the ball, or
after the scenario's 400 steps (``max_steps`` can cut them shorter). The last is a truncation,
every other end a termination; all players end together.

Metrics in every player's info:

- ``score_reward``: the goal difference of this step (+1 scored, -1 conceded, else 0);
- ``score``: 1.0 once the controlled team has scored in the episode, else 0.0. Academy
  episodes end at the first goal, so at the episode's last step it is the episode outcome, and
  its mean over evaluation episodes is the paper's GRF "average score" (score rate).

:meth:`state` is the first player's ``simple115v2`` vector (already a global view).
"""

from __future__ import annotations

import contextlib
import io
import warnings
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

#: gfootball level -> number of players the agent controls (the RPMAT/MAT settings)
GRF_SCENARIOS = {
    "academy_3_vs_1_with_keeper": 3,
    "academy_counterattack_easy": 4,
    "academy_pass_and_shoot_with_keeper": 2,
}
OBS_DIM = 115  # simple115v2
N_ACTIONS = 19  # gfootball's default action set


def _create_gfootball(scenario: str, n_agents: int, rewards: str, other_config: dict) -> Any:
    """Build gfootball's gym env, importing gym quietly (its NumPy-2 banner and old-API warnings)."""
    try:
        with contextlib.redirect_stderr(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import gfootball.env as football_env
    except ImportError as err:  # pragma: no cover - depends on the optional extra
        raise ImportError(
            "Google Research Football needs the football extra: run `bash scripts/install_football.sh` "
            "in the project's venv (Debian packages, then gfootball==2.10.2 built with "
            "--no-build-isolation)"
        ) from err
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return football_env.create_environment(
            env_name=scenario,
            representation="simple115v2",
            rewards=rewards,
            number_of_left_players_agent_controls=n_agents,
            render=False,
            write_goal_dumps=False,
            write_full_episode_dumps=False,
            write_video=False,
            other_config_options=other_config,
        )


class FootballParallelEnv(ParallelEnv):
    """A Google Research Football scenario with every controlled player as an agent.

    :param scenario: gfootball level name (``"academy_3_vs_1_with_keeper"``, ...)
    :param rewards: gfootball's comma-separated reward list (``"scoring"``,
        ``"scoring,checkpoints"``)
    :param n_agents: controlled players; ``None`` takes the paper's number for the known
        scenarios (:data:`GRF_SCENARIOS`)
    :param max_steps: cut episodes after this many steps (truncation); ``None`` keeps the
        scenario's own limit (400 for the academy)
    :param render_mode: only ``None`` is supported
    :param other_config_options: extra gfootball ``Config`` values
    """

    metadata = {"name": "gfootball_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(
        self,
        scenario: str = "academy_3_vs_1_with_keeper",
        rewards: str = "scoring,checkpoints",
        n_agents: int | None = None,
        max_steps: int | None = None,
        render_mode: str | None = None,
        other_config_options: dict | None = None,
    ) -> None:
        if render_mode is not None:
            raise ValueError(f"FootballParallelEnv has no render modes (got render_mode={render_mode!r})")
        if n_agents is None:
            if scenario not in GRF_SCENARIOS:
                raise ValueError(f"n_agents is required for scenario {scenario!r} (known defaults: {GRF_SCENARIOS})")
            n_agents = GRF_SCENARIOS[scenario]
        if n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {n_agents}")
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 or None, got {max_steps}")
        unknown = {r.strip() for r in rewards.split(",")} - {"scoring", "checkpoints"}
        if unknown:
            raise ValueError(f"unknown gfootball rewards {sorted(unknown)}: use 'scoring' and/or 'checkpoints'")
        self.scenario = scenario
        self.rewards = rewards
        self.render_mode = render_mode
        self.max_steps = max_steps
        self.possible_agents = [f"player_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        #: gfootball's "idle" action
        self.noop_action = 0
        self._obs_space = spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        self._act_space = spaces.Discrete(N_ACTIONS)
        self.observation_spaces = {a: self._obs_space for a in self.possible_agents}
        self.action_spaces = {a: self._act_space for a in self.possible_agents}
        #: space of :meth:`state`
        self.state_space = spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)

        self._env = _create_gfootball(scenario, n_agents, rewards, dict(other_config_options or {}))
        self._config = self._env.unwrapped._config  # gfootball's Config: holds the engine seed
        self._episode_limit = int(self._env.unwrapped._env._config.ScenarioConfig().game_duration)
        self._rng = np.random.default_rng()
        self._obs = np.zeros((n_agents, OBS_DIM), np.float32)
        self._t = 0
        self._score = 0.0

    # -- PettingZoo API -------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        # gfootball draws each episode's engine seed from Python's global `random`; draw it from
        # our generator instead (and the team-processing order that the seed's parity picks), so
        # that reset(seed=s) replays the same episodes for the same actions.
        engine_seed = int(self._rng.integers(0, 2**31 - 1))
        self._config["game_engine_random_seed"] = engine_seed
        self._config["reverse_team_processing"] = bool(engine_seed % 2)
        self._set_obs(self._env.reset())
        self.agents = list(self.possible_agents)
        self._t = 0
        self._score = 0.0
        info = {"score_reward": 0.0, "score": 0.0}
        return self._split(), {a: info for a in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("step() called after the episode ended: call reset() first")
        act = [int(actions.get(a, self.noop_action)) for a in self.possible_agents]
        obs, reward, done, info = self._env.step(act)
        self._set_obs(obs)
        self._t += 1
        score_reward = float(info.get("score_reward", 0.0))
        if score_reward > 0:
            self._score = 1.0
        reward = np.asarray(reward, dtype=np.float64).reshape(-1)
        cut = self.max_steps is not None and self._t >= self.max_steps
        # The scenario's own limit (no goal at that step) is a truncation, any other end is not.
        limit = (done and self._t >= self._episode_limit and score_reward == 0) or (cut and not done)
        terminated, truncated = bool(done) and not limit, limit
        env_info = {"score_reward": score_reward, "score": self._score}
        agents = self.agents
        rewards = {a: float(reward[i]) for i, a in enumerate(agents)}
        terminations = {a: terminated for a in agents}
        truncations = {a: truncated for a in agents}
        infos = {a: env_info for a in agents}
        if terminated or truncated:
            self.agents = []
        return self._split(agents), rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        return self._obs[0].copy()

    def render(self) -> None:
        return None

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None

    # -- helpers --------------------------------------------------------------------------------
    def _set_obs(self, obs: Any) -> None:
        self._obs = np.asarray(obs, dtype=np.float32).reshape(len(self.possible_agents), OBS_DIM)

    def _split(self, agents: list[str] | None = None) -> dict[str, np.ndarray]:
        agents = self.possible_agents if agents is None else agents
        return {a: self._obs[i].copy() for i, a in enumerate(agents)}


def make_grf(
    scenario: str = "academy_3_vs_1_with_keeper", rewards: str = "scoring,checkpoints", **kwargs: Any
) -> FootballParallelEnv:
    """Factory used by the registry (``grf_*`` entries).

    :param scenario: gfootball level name
    :param rewards: gfootball's reward list
    :param kwargs: forwarded to :class:`FootballParallelEnv` (``n_agents``, ``max_steps``, ...)
    :return: the PettingZoo parallel env
    """
    return FootballParallelEnv(scenario=scenario, rewards=rewards, **kwargs)
