"""The order game: a team task where only the right acting order pays.

Each episode one agent, drawn uniformly, is the *leader*. At every step a target symbol is
drawn from ``n_symbols`` (k); the leader observes the target, every other agent observes a
decoy drawn uniformly from all k symbols, independently of the target (so a decoy carries no
information about it). The observation of an agent is the one-hot of its symbol followed by a
leader flag: 1 for the leader, at every step (``reveal="always"``) or only at the first step
of the episode (``reveal="first"``); 0 otherwise and always 0 for the other agents. Every
agent then picks a symbol, and every agent receives the same reward: the fraction of agents
that picked the target. All agents truncate after ``episode_length`` steps. ``infos[agent]``
carries ``"leader"`` (the leader's index in ``possible_agents``) for evaluation only; it is
not part of any observation, and ``state()`` is the concatenation of the observations, so
it tells no more about the leader than they do.

Expected reward per step (n agents, k symbols), for a policy that plays each case optimally:

* **Random guessing**: ``1/k``.
* **Simultaneous / order-blind play**: ``(1 + (n-1)/k) / n``. The leader plays its symbol
  (always right); no other agent has any information about the target, and playing its own
  decoy is as good as any guess (right with probability ``1/k``).
* **A fixed order** (the same agent order every step): ``((n+1)/2 + (n-1)/(2k)) / n``. The
  leader is at a uniformly random position ``p`` (it is drawn uniformly), so it acts first
  only with probability ``1/n``, but a follower sees the earlier actions: "the leader plays its
  symbol, the first agent plays its own symbol, every other non-leader copies the agent just
  before it" makes everybody after the leader right, while the ``p-1`` agents before it can
  only guess (they have seen nothing about the target). That is ``n-p+1 + (p-1)/k`` right
  agents, and averaging over ``p`` gives the value above; no policy does better, since agents
  before the leader can only guess. n = 2, k = 4: 0.8125 (order-blind 0.625). For n = 2 the
  tests check, by enumerating every deterministic policy, that this and the order-blind value
  are the optima.
* **A uniformly random order**, resampled every step independently of the observations: the
  same value as a fixed order. The leader's position is again uniform and the same "copy
  the agent before you" rule is optimal; it only needs each agent to see the action just
  before its own, which an autoregressive decoder does in any order.
* **Leader first, followers copy**: ``1``. The order puts the agent whose flag is set first
  and everyone copies the first action.

``reveal="always"``: all of these are reached by memoryless policies. ``reveal="first"``:
the flag is seen only at step 0, so these values (except random guessing and order-blind
play, which need no flag: "everybody plays its own symbol" gets the order-blind value) need
a policy that remembers the flag through the episode (a recurrent policy or role encoder). A
memoryless policy gets them at step 0 only; after that nobody can tell the leader, and
playing its own symbol or copying the first agent both give the order-blind value (agents
seeing the same symbol could do slightly better with a majority vote; no value is given for
that). :func:`expected_rewards` returns the values above.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

REVEAL_MODES = ("always", "first")


def expected_rewards(n_agents: int, n_symbols: int) -> dict[str, float]:
    """Expected reward per step of the order game under each kind of play.

    See the module docstring for the reasoning. With ``reveal="first"`` the values other
    than ``"random"`` and ``"order_blind"`` assume the policy remembers the leader flag.

    :param n_agents: number of agents (n)
    :param n_symbols: number of symbols (k)
    :return: ``{"random", "order_blind", "fixed_order", "random_order", "leader_first"}``
    """
    n, k = int(n_agents), int(n_symbols)
    _validate(n, k, 1, "always")
    ordered = ((n + 1) / 2 + (n - 1) / (2 * k)) / n
    return {
        "random": 1.0 / k,
        "order_blind": (1.0 + (n - 1) / k) / n,
        "fixed_order": ordered,
        "random_order": ordered,
        "leader_first": 1.0,
    }


def _validate(n_agents: Any, n_symbols: Any, episode_length: Any, reveal: Any) -> None:
    for name, value, low in (
        ("n_agents", n_agents, 1),
        ("n_symbols", n_symbols, 2),
        ("episode_length", episode_length, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"order game: {name} must be an integer >= {low}, got {value!r}.")
    if reveal not in REVEAL_MODES:
        raise ValueError(f"order game: reveal must be one of {REVEAL_MODES}, got {reveal!r}.")


class OrderGameEnv(ParallelEnv):
    """PettingZoo parallel env of the order game (see the module docstring).

    :param n_agents: number of agents, one of which is the leader
    :param n_symbols: number of symbols k (the action space is ``Discrete(k)``)
    :param episode_length: steps per episode (all agents truncate then)
    :param reveal: ``"always"``: the leader flag is visible at every step; ``"first"``: only at
        the first step of the episode
    :param render_mode: unused (no rendering), accepted for API uniformity
    """

    metadata = {"name": "order_game_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(
        self,
        n_agents: int = 4,
        n_symbols: int = 4,
        episode_length: int = 8,
        reveal: str = "always",
        render_mode: str | None = None,
    ) -> None:
        _validate(n_agents, n_symbols, episode_length, reveal)
        if render_mode is not None:
            raise ValueError(f"order game: no render modes, got render_mode={render_mode!r}.")
        self.n_symbols = int(n_symbols)
        self.episode_length = int(episode_length)
        self.reveal = reveal
        self.render_mode = None
        self.possible_agents = [f"agent_{i}" for i in range(int(n_agents))]
        self.agents: list[str] = []
        k = self.n_symbols
        self._obs_space = spaces.Box(0.0, 1.0, (k + 1,), dtype=np.float32)
        self._act_space = spaces.Discrete(k)
        self.observation_spaces = {a: self._obs_space for a in self.possible_agents}
        self.action_spaces = {a: self._act_space for a in self.possible_agents}
        self.state_space = spaces.Box(0.0, 1.0, (int(n_agents) * (k + 1),), dtype=np.float32)
        self._rng = np.random.default_rng()
        self._obs = np.zeros((int(n_agents), k + 1), dtype=np.float32)
        self.leader = 0
        self.target = 0
        self._t = 0

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def _draw(self) -> None:
        """Draw this step's target and decoys and fill the observations."""
        n, k = len(self.possible_agents), self.n_symbols
        symbols = self._rng.integers(k, size=n)
        self.target = int(symbols[self.leader])
        self._obs[:] = 0.0
        self._obs[np.arange(n), symbols] = 1.0
        if self.reveal == "always" or self._t == 0:
            self._obs[self.leader, k] = 1.0

    def _observations(self) -> dict[str, np.ndarray]:
        return {a: self._obs[i].copy() for i, a in enumerate(self.possible_agents)}

    def _infos(self) -> dict[str, dict[str, Any]]:
        info = {"leader": self.leader}
        return {a: info for a in self.possible_agents}

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self._t = 0
        self.leader = int(self._rng.integers(len(self.possible_agents)))
        self._draw()
        return self._observations(), self._infos()

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("order game: step() after the episode ended; call reset().")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"order game: no action for {missing}.")
        right = 0
        for a in self.agents:
            act = int(actions[a])
            if not 0 <= act < self.n_symbols:
                raise ValueError(f"order game: action {act} of {a!r} is outside Discrete({self.n_symbols}).")
            right += act == self.target
        reward = right / len(self.agents)
        self._t += 1
        done = self._t >= self.episode_length
        self._draw()
        obs, infos = self._observations(), self._infos()
        rewards = {a: reward for a in self.agents}
        terminations = {a: False for a in self.agents}
        truncations = {a: done for a in self.agents}
        if done:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The concatenated observations of this step (no more about the leader than they carry)."""
        return self._obs.reshape(-1).copy()

    def render(self) -> None:
        return None

    def close(self) -> None:
        pass


def make_order_game(
    n_agents: int = 4,
    n_symbols: int = 4,
    episode_length: int = 8,
    reveal: str = "always",
    render_mode: str | None = None,
) -> OrderGameEnv:
    """Registry factory for :class:`OrderGameEnv` (same arguments)."""
    return OrderGameEnv(n_agents, n_symbols, episode_length, reveal, render_mode)
