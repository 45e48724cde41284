"""Which agent acts at which position: order statistics of a trained transformer policy.

``evaluate.py --orders`` runs evaluation episodes through :meth:`RPMATPolicy.act` (which also
returns the order and the role vectors) and counts, for every decoding position ``k``, how
often each agent, and each role, acted there. On the order game it also reports the
*leader-first rate*: the fraction of steps whose first actor is the leader (chance: ``1/n``),
which is what a learned order has to discover there. Beside the counts it reports the order's
and the roles' diagnostics over the same steps (:mod:`sb3_rpmat.analysis.liveness`, the
numbers training logs under ``order/`` and ``roles/``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecEnv

from sb3_rpmat.analysis.liveness import LivenessRecorder
from sb3_rpmat.analysis.playback import Rollout


@dataclass
class OrderStats:
    """Counts over ``n_steps`` joint steps.

    :param agent_position: ``(n_agents, n_agents)``: ``[i, k]`` = steps where agent ``i`` acted at position ``k``
    :param role_position: ``(n_roles, n_agents)``: ``[r, k]`` = agent-steps where the agent at position ``k``
        had role ``r`` (argmax of its role vector); ``None`` for presets without roles
    :param leader_first: steps whose first actor was the leader (order game), else ``None``
    :param leader_steps: steps where the leader was known
    """

    agent_position: np.ndarray
    role_position: np.ndarray | None
    leader_first: int | None
    leader_steps: int
    n_steps: int
    n_episodes: int
    first_vs_leader: np.ndarray | None = None  # (n, n): [i, j] = steps with agent i first and leader j
    #: ``order/...`` and ``roles/...`` diagnostics over the same steps (:func:`sb3_rpmat.analysis.liveness.liveness`)
    liveness: dict[str, float] | None = None
    deterministic: bool = True

    @property
    def leader_from_first_rate(self) -> float | None:
        """How well the first actor tells who leads: the best map first agent -> leader, its hit rate.

        1.0 for leader-first play, and for any order whose first actor is a function of the
        leader (with two agents, "the non-leader goes first"); the leader's base rate for an
        order that ignores it (a fixed order). An order can still carry the leader in a way this
        misses: through which agent goes first *given the current observations*.
        """
        if self.first_vs_leader is None or not self.first_vs_leader.sum():
            return None
        return float(self.first_vs_leader.max(axis=1).sum() / self.first_vs_leader.sum())

    @property
    def n_agents(self) -> int:
        return self.agent_position.shape[0]

    @property
    def leader_first_rate(self) -> float | None:
        return None if not self.leader_steps or self.leader_first is None else self.leader_first / self.leader_steps

    def frequencies(self, counts: np.ndarray) -> np.ndarray:
        """Column-normalised ``counts``: each position's distribution over agents (or roles)."""
        return counts / np.maximum(counts.sum(axis=0, keepdims=True), 1)

    def markdown(self) -> str:
        """The tables (frequencies per position) and the leader-first rate as Markdown."""
        positions = " | ".join(f"pos {k}" for k in range(self.n_agents))
        lines = [f"Order statistics over {self.n_steps} steps ({self.n_episodes} episodes): "
                 "share of steps in which each agent / role acted at each position.", ""]
        for name, counts in (("agent", self.agent_position), ("role", self.role_position)):
            if counts is None:
                continue
            freq = self.frequencies(counts)
            lines += [f"| {name} | {positions} |", "|---" * (self.n_agents + 1) + "|"]
            lines += [f"| {name} {i} | " + " | ".join(f"{v:.3f}" for v in row) + " |" for i, row in enumerate(freq)]
            lines.append("")
        if self.leader_first_rate is not None:
            lines.append(f"leader-first rate: {self.leader_first_rate:.3f} over {self.leader_steps} steps "
                         f"(chance {1 / self.n_agents:.3f}); leader told by the first actor: "
                         f"{self.leader_from_first_rate:.3f}")
        if self.liveness:
            mode = "greedy" if self.deterministic else "sampled"
            lines += ["", f"Order and role diagnostics ({mode} actions):", "", "| diagnostic | value |", "|---|---|"]
            lines += [f"| {key} | {value:.3f} |" for key, value in self.liveness.items()]
        return "\n".join(lines)


def collect_order_stats(
    model: BaseAlgorithm, venv: VecEnv, n_episodes: int = 32, deterministic: bool = True, progress: bool = False
) -> OrderStats:
    """Run ``n_episodes`` episodes (at least) with the model's policy and count orders and roles.

    ``venv`` may be normalised (the policy sees what it trained on); ``progress`` shows the episodes done.

    :raises ValueError: the policy has no agent order (MAPPO / IPPO act simultaneously)
    """
    rollout = Rollout(model, venv, n_episodes, deterministic, progress="orders" if progress else None)
    n = int(venv.observation_space["obs"].shape[0])  # type: ignore[index]
    agent_position = np.zeros((n, n), dtype=np.int64)
    role_counts: np.ndarray | None = None
    leader_first = leader_steps = n_steps = 0
    first_vs_leader = np.zeros((n, n), dtype=np.int64)
    positions = np.arange(n)
    recorder = LivenessRecorder(bool(getattr(rollout.policy, "learns_order", False)))
    for obs, out, leaders in rollout:
        recorder.add(out.scores, out.order, out.roles if rollout.policy.role_mode != "none" else None,
                     th.as_tensor(obs["alive"]), out.role_probs)
        order = out.order.cpu().numpy()  # (n_envs, n): order[:, k] = agent at position k
        np.add.at(agent_position, (order, np.broadcast_to(positions, order.shape)), 1)
        if out.roles is not None and rollout.policy.role_mode != "none":
            roles = out.roles.argmax(-1).cpu().numpy()  # (n_envs, n) per agent
            if role_counts is None:
                role_counts = np.zeros((out.roles.shape[-1], n), dtype=np.int64)
            position_roles = np.take_along_axis(roles, order, 1)  # (n_envs, n): role of the k-th actor
            np.add.at(role_counts, (position_roles, np.broadcast_to(positions, order.shape)), 1)
        known = np.asarray(leaders) >= 0
        leader_steps += int(known.sum())
        leader_first += int((order[known, 0] == np.asarray(leaders)[known]).sum())
        np.add.at(first_vs_leader, (order[known, 0], np.asarray(leaders)[known]), 1)
        n_steps += len(leaders)
    return OrderStats(agent_position, role_counts, leader_first if leader_steps else None, leader_steps,
                      n_steps, rollout.episodes, first_vs_leader if leader_steps else None,
                      recorder.summary(rollout.policy.order_logits), deterministic)


def order_follows_the_leader(model: BaseAlgorithm, n_agents: int, n_symbols: int, seed: int = 0) -> float:
    """Order game, ``reveal="first"``: share of observations whose greedy order changes with the leader.

    Two histories that differ only in the step-0 leader flag (agent 0 vs agent 1), then the same
    step-1 observation: a policy whose order uses the role history must order them differently
    (the decoder sees nothing else of the past); PMAT and MAT cannot (their order ignores history).
    Observations are built in the order game's layout (one-hot symbol, leader flag, one-hot id);
    agent 0 leading is compared with agent 1 leading, over all symbol combinations of agents 0
    and 1 (the others, if any, see symbol 0). Both histories act from the same torch random state,
    so a policy whose order draws random numbers (``rpmat_random``'s roles, a policy sampling its
    order or roles when greedy) differs only where the history moves it, not by its draws.
    """
    policy: Any = model.policy
    k, n = n_symbols, n_agents
    rng = np.random.default_rng(seed)

    def obs(symbols, flag_agent):
        rows = np.zeros((1, n, k + 1 + n), np.float32)
        for i, sym in enumerate(symbols):
            rows[0, i, sym] = 1.0
            rows[0, i, k + 1 + i] = 1.0
        if flag_agent is not None:
            rows[0, flag_agent, k] = 1.0
        return {"obs": th.as_tensor(rows), "state": th.zeros(1, n * (k + 1)), "alive": th.ones(1, n),
                "action_mask": th.ones(1, n, k)}

    differ = total = 0
    for a in range(k):
        for b in range(k):
            orders = []
            first_symbols = rng.integers(k, size=n)
            for leader in (0, 1):
                first, now = obs(first_symbols, leader), obs((a, b) + (0,) * (n - 2), None)
                memory = policy.advance_memory(None, first["obs"], th.ones(1, dtype=th.bool))
                memory = policy.advance_memory(memory, now["obs"], th.zeros(1, dtype=th.bool))
                with th.random.fork_rng(devices=[]):  # the same draws for both leaders; the caller's
                    th.manual_seed(seed * k * k + a * k + b)  # stream is left as it was
                    orders.append(policy.act(now, memory, deterministic=True).order[0].tolist())
            differ += int(orders[0] != orders[1])
            total += 1
    return differ / total


def plot_order_stats(stats: OrderStats, path: str | Path, title: str = "") -> Path:
    """Heat-maps of the agent (and role) frequencies per position, saved as a PNG."""
    try:
        from matplotlib.figure import Figure  # no pyplot: leaves the user's backend alone
    except ImportError:
        raise ImportError("the heat-map needs matplotlib: pip install -e .[plots]") from None
    panels = [("agent", stats.agent_position)]
    if stats.role_position is not None:
        panels.append(("role", stats.role_position))
    fig = Figure(figsize=(4.2 * len(panels), 3.8))
    axes = fig.subplots(1, len(panels), squeeze=False)
    for ax, (name, counts) in zip(axes[0], panels):
        freq = stats.frequencies(counts)
        image = ax.imshow(freq, vmin=0, vmax=1, cmap="viridis", aspect="auto")
        ax.set_xlabel("position in the order")
        ax.set_ylabel(name)
        ax.set_xticks(range(freq.shape[1]))
        ax.set_yticks(range(freq.shape[0]))
        if freq.size <= 100:
            for (r, c), v in np.ndenumerate(freq):
                ax.text(c, r, f"{v:.2f}", ha="center", va="center", color="white" if v < 0.6 else "black", fontsize=8)
        fig.colorbar(image, ax=ax, fraction=0.046)
    subtitle = "" if stats.leader_first_rate is None else f"leader first {stats.leader_first_rate:.2f}"
    fig.suptitle(" - ".join(t for t in (title, subtitle) if t))
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return Path(path)
