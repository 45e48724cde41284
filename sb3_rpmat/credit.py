"""Credit-assignment study (paper Section IV-C, Fig. 4): do the priority scores track marginal contributions?

``evaluate.py <run> --credit`` runs evaluation episodes through :meth:`RPMATPolicy.act` and
records, at every step and for every live agent ``i``:

* its priority score ``S_i`` (RGCA, Eq 8-10; PMAT's observation scorer for ``pmat``);
* its role: the argmax of its role vector ``g_i`` (``rpmat``, ``rpmat_fix``, and
  ``rpmat_random`` when sampling); presets without role vectors group by agent index;
* the episode it belongs to (episodes are numbered per env as they start);
* its *marginal contribution* ``c_i``, the paper's proxy: the change of the value estimate
  when agent ``i``'s local observation is replaced by noise, the other agents held fixed::

      V_team(o)  = mean of the per-agent values V(o_hat_j) over the live agents j
      c_i        = 1/K sum_k | V_team(o) - V_team(o with o_i's local features <- eps_k) |
      eps_k      ~ N(mu_i, sigma_i^2) per feature, independently for each of K draws (default 8)

  ``mu_i, sigma_i`` are the per-feature mean and standard deviation of agent ``i``'s local
  features over all recorded steps where it was alive (what the policy saw, i.e. after the
  run's observation normalisation), so the noise stays on the data's scale and padding
  columns (constant 0) stay 0. The one-hot agent-id columns are kept. The absolute value is
  taken per draw, so changes of opposite sign do not cancel.

Normalisation (Fig. 4 puts both on one axis): scores and contributions are each min-max
normalised over *all live agent-steps of the study* (every role, step and episode together),
``x' = (x - min x) / (max x - min x)`` with the min and max of that quantity (the score's own,
the contribution's own), so both lie in [0, 1]. One affine map per quantity for the whole study:
a role's normalised mean is the same map of its raw mean, so no rank statistic below depends on
the normalisation.

What is reported (:meth:`CreditStudy.markdown`, :func:`write_role_table`, :func:`plot_credit`):

* **per role** (the paper's comparison, Fig. 4): agent-steps, episodes, mean and std of the
  normalised score and contribution, the raw means, and on the order game the share of the
  role's agent-steps held by the leader; then the Spearman correlation *across roles* of the
  role means (score vs contribution) with a percentile bootstrap CI over **episodes**: each
  resample draws as many episodes as were recorded, with replacement, keeps every agent-step
  of a drawn episode, recomputes each role's mean score and contribution and the Spearman
  correlation over the roles present. Episodes, not steps, because the steps of one episode
  share its leader, its roles and its history, so they are not independent draws. Resamples
  where fewer than two roles remain or one side ties everywhere have no correlation and are
  left out (``group_boot_valid`` is the share kept). With R roles this statistic takes few
  values (2 roles: only -1 or +1), so its interval is coarse by nature;
* **per step**: the Spearman rank correlation between scores and contributions over all live
  agent-steps, with a percentile bootstrap confidence interval that resamples whole steps (all
  agents of a step together);
* both intervals 1000 resamples at 95 % by default, seeded (``seed``);
* on the order game (``info["leader"]``): the leader's mean contribution against the other
  agents', and how often the leader has the largest contribution (chance ``1/n``). Only the
  leader sees the target, so a value that learned the game must depend on the leader most.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from sb3_rpmat.common.rollout import Rollout

TensorDict = dict[str, th.Tensor]
ValueFn = Callable[[TensorDict], th.Tensor]

CONTRIBUTION = ("mean over K noise draws of |V_team(o) - V_team(o with agent i's local features replaced by "
                "N(mu_i, sigma_i^2) noise)|; V_team = mean per-agent value over live agents; mu_i, sigma_i = "
                "per-feature mean/std of agent i's local features over the recorded steps; agent-id columns kept")
NORMALISATION = ("min-max over all live agent-steps of the study, scores and contributions each with their own "
                 "min and max: (x - min) / (max - min)")
ROLE_BOOTSTRAP = ("percentile bootstrap over episodes (all agent-steps of a drawn episode kept), role means and "
                  "their Spearman recomputed per resample over the roles present")
TABLE_COLUMNS = ("count", "episodes", "score_norm_mean", "score_norm_std", "contribution_norm_mean",
                 "contribution_norm_std", "score_mean", "contribution_mean", "leader_share")


# ------------------------------------------------------------------------------ recording
def _groups_by_role(policy: Any) -> bool:
    """Whether the policy's role vectors name a role (else agents are grouped by index).

    RPMAT-Random draws a random one-hot role greedy or not, so its roles are named too.
    """
    mode = getattr(policy, "role_mode", "none")
    return mode in ("learned", "agent_id", "random")


class EpisodeIds(VecEnvWrapper):
    """Numbers episodes: ``current[e]`` is the id of env ``e``'s running episode (ids 0, 1, ... as they start)."""

    def __init__(self, venv: VecEnv) -> None:
        super().__init__(venv)
        self.current = np.arange(self.num_envs)
        self.started = self.num_envs

    def reset(self) -> VecEnvObs:
        self.current, self.started = np.arange(self.num_envs), self.num_envs
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        for env in np.flatnonzero(dones):  # the next observation of env starts a new episode
            self.current[env], self.started = self.started, self.started + 1
        return obs, rewards, dones, infos


# -------------------------------------------------------------------------- contributions
def team_value(per_agent: th.Tensor, alive: th.Tensor) -> th.Tensor:
    """Mean of the per-agent values ``(B, n)`` over the live agents: ``(B,)``."""
    alive = alive.to(per_agent.dtype)
    return (per_agent * alive).sum(-1) / alive.sum(-1).clamp_min(1.0)


def noise_statistics(local: np.ndarray, alive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-agent, per-feature mean and std of the local features over the steps each agent was alive.

    :param local: ``(T, n, d)`` local features (agent-id columns removed)
    :param alive: ``(T, n)`` bool
    :return: ``mean, std``, both ``(n, d)`` (zeros for an agent that was never alive)
    """
    weight = alive[..., None].astype(np.float64)  # (T, n, 1)
    count = np.maximum(weight.sum(0), 1.0)  # (n, 1)
    mean = (local * weight).sum(0) / count
    std = np.sqrt((((local - mean) ** 2) * weight).sum(0) / count)
    return mean.astype(np.float32), std.astype(np.float32)


def marginal_contributions(
    value_fn: ValueFn,
    obs: dict[str, np.ndarray],
    n_draws: int = 8,
    seed: int = 0,
    device: th.device | str = "cpu",
    batch_size: int = 4096,
) -> np.ndarray:
    """``c[t, i]``: mean absolute change of ``V_team`` when agent ``i``'s local features become noise.

    See the module docstring for the definition. The last ``n`` columns of ``obs["obs"]`` are
    the one-hot agent ids and are kept.

    :param value_fn: per-agent values ``(B, n)`` of a joint observation dict (``policy.agent_values``)
    :param obs: recorded joint observations, each key ``(T, ...)``; ``obs["obs"]`` is ``(T, n, obs_dim)``
    :param n_draws: noise draws K per agent and step
    :param seed: seed of the noise
    :param batch_size: rows per call of ``value_fn``
    :return: ``(T, n)``, NaN where the agent was not alive
    """
    if n_draws < 1:
        raise ValueError(f"n_draws must be >= 1, got {n_draws}")
    agent_obs = np.asarray(obs["obs"], dtype=np.float32)
    n_steps, n, obs_dim = agent_obs.shape
    n_local = obs_dim - n  # (T, n, n_local) local features, then n id columns
    alive = np.asarray(obs["alive"]) > 0
    mean, std = (th.as_tensor(a, device=device) for a in noise_statistics(agent_obs[..., :n_local], alive))
    gen = th.Generator().manual_seed(seed)
    tensors = {k: th.as_tensor(agent_obs if k == "obs" else np.asarray(v), device=device) for k, v in obs.items()}
    chunk = max(1, batch_size // n_draws)
    contributions = np.full((n_steps, n), np.nan)
    with th.no_grad():
        for start in range(0, n_steps, chunk):
            rows = slice(start, min(start + chunk, n_steps))
            part = {k: v[rows] for k, v in tensors.items()}
            base = team_value(value_fn(part), part["alive"])  # (c,)
            repeated = {k: v.repeat_interleave(n_draws, 0) for k, v in part.items()}  # (c * K, ...)
            for i in range(n):
                noisy = dict(repeated, obs=repeated["obs"].clone())
                eps = th.randn(noisy["obs"].shape[0], n_local, generator=gen).to(device)  # (c * K, n_local)
                noisy["obs"][:, i, :n_local] = mean[i] + std[i] * eps
                value = team_value(value_fn(noisy), noisy["alive"]).view(-1, n_draws)  # (c, K)
                contributions[rows, i] = (value - base[:, None]).abs().mean(1).cpu().numpy()
    contributions[~alive] = np.nan
    return contributions


# ----------------------------------------------------------------------------- statistics
def _rankdata() -> Callable[..., np.ndarray]:
    try:
        from scipy.stats import rankdata
    except ImportError:
        raise ImportError("the credit study needs scipy: pip install -e .[plots]") from None
    return rankdata


def _row_spearman(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Spearman correlation of each row of ``x`` with the same row of ``y`` (``(B, N)``; NaN = missing)."""
    rankdata = _rankdata()
    rx = rankdata(x, axis=1, nan_policy="omit")  # ties get their mean rank; NaN stays NaN
    ry = rankdata(y, axis=1, nan_policy="omit")
    rx = rx - np.nanmean(rx, axis=1, keepdims=True)
    ry = ry - np.nanmean(ry, axis=1, keepdims=True)
    denominator = np.sqrt(np.nansum(rx**2, axis=1) * np.nansum(ry**2, axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = np.nansum(rx * ry, axis=1) / denominator
    return np.where(denominator > 0, rho, np.nan)  # a constant side has no rank correlation


def spearman_with_ci(
    scores: np.ndarray, contributions: np.ndarray, n_boot: int = 1000, level: float = 0.95, seed: int = 0
) -> tuple[float, float, float]:
    """Spearman correlation of ``(T, n)`` scores and contributions, with a bootstrap interval over steps.

    Entries that are NaN in either array (dead agents) are left out. Each resample draws ``T``
    steps with replacement and keeps all agents of a drawn step; the interval holds the
    ``(1 - level) / 2`` and ``(1 + level) / 2`` quantiles of the resampled correlations.

    :return: ``(rho, low, high)``; NaN when one side is constant
    """
    if n_boot < 1 or not 0 < level < 1:
        raise ValueError(f"need n_boot >= 1 and 0 < level < 1, got {n_boot}, {level}")
    missing = np.isnan(scores) | np.isnan(contributions)
    x = np.where(missing, np.nan, scores).astype(float)
    y = np.where(missing, np.nan, contributions).astype(float)
    rho = float(_row_spearman(x.reshape(1, -1), y.reshape(1, -1))[0])
    rng = np.random.default_rng(seed)
    n_steps = x.shape[0]
    per_chunk = max(1, 2_000_000 // max(x.size, 1))
    boots = []
    for start in range(0, n_boot, per_chunk):
        idx = rng.integers(n_steps, size=(min(per_chunk, n_boot - start), n_steps))  # (b, T) resampled steps
        boots.append(_row_spearman(x[idx].reshape(len(idx), -1), y[idx].reshape(len(idx), -1)))
    boot = np.concatenate(boots)
    boot = boot[~np.isnan(boot)]
    if boot.size == 0:
        return rho, float("nan"), float("nan")
    low, high = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2])
    return rho, float(low), float(high)


def min_max(x: np.ndarray) -> np.ndarray:
    """``(x - min) / (max - min)`` over the non-NaN entries (all 0 when they are constant)."""
    low, high = np.nanmin(x), np.nanmax(x)
    return (x - low) / (high - low) if high > low else np.where(np.isnan(x), np.nan, 0.0)


def normalised(scores: np.ndarray, contributions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The study's normalisation (module docstring): ``live`` mask, min-max scores, min-max contributions.

    :return: ``(live, scores', contributions')``, all ``(T, n)``; NaN where the agent is not live
    """
    live = ~(np.isnan(scores) | np.isnan(contributions))
    return live, min_max(np.where(live, scores, np.nan)), min_max(np.where(live, contributions, np.nan))


def role_spearman_with_ci(
    scores: np.ndarray,
    contributions: np.ndarray,
    groups: np.ndarray,
    episodes: np.ndarray,
    n_boot: int = 1000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float, float]:
    """Spearman correlation across roles of the role means, with a percentile bootstrap interval over episodes.

    Each resample draws the recorded episodes with replacement (as many as there are), keeps
    every live agent-step of a drawn episode, and correlates the per-role mean scores with the
    per-role mean contributions over the roles present in the resample (module docstring).

    :param scores: ``(T, n)``, NaN where dead (as ``contributions``)
    :param groups: ``(T, n)`` role of each agent-step
    :param episodes: ``(T,)`` episode id of each step
    :return: ``(rho, low, high, valid)``: ``valid`` is the share of resamples that had a correlation
        (at least two roles, neither side constant); ``rho`` NaN with fewer than two roles
    """
    if n_boot < 1 or not 0 < level < 1:
        raise ValueError(f"need n_boot >= 1 and 0 < level < 1, got {n_boot}, {level}")
    live = ~(np.isnan(scores) | np.isnan(contributions))
    _, role = np.unique(groups[live], return_inverse=True)
    _, episode = np.unique(np.broadcast_to(episodes[:, None], live.shape)[live], return_inverse=True)
    n_episodes, n_roles = episode.max(initial=-1) + 1, role.max(initial=-1) + 1
    sums = np.zeros((3, n_episodes, n_roles))  # agent-steps, score sum, contribution sum per (episode, role)
    for k, values in enumerate((np.ones(live.sum()), scores[live], contributions[live])):
        np.add.at(sums[k], (episode, role), values)

    def rho_of(weights: np.ndarray) -> np.ndarray:  # (B, E) episode multiplicities -> (B,) Spearman
        count, score, contribution = (weights @ part for part in sums)  # each (B, R)
        with np.errstate(invalid="ignore", divide="ignore"):
            return _row_spearman(np.where(count > 0, score / count, np.nan), contribution / count)

    rho = float(rho_of(np.ones((1, n_episodes)))[0]) if n_roles >= 2 else float("nan")
    if n_roles < 2 or n_episodes < 2:
        return rho, float("nan"), float("nan"), 0.0
    rng = np.random.default_rng(seed)
    draws = rng.integers(n_episodes, size=(n_boot, n_episodes))  # (B, E) resampled episodes
    weights = np.zeros((n_boot, n_episodes))
    np.add.at(weights, (np.arange(n_boot)[:, None], draws), 1.0)
    boot = rho_of(weights)
    boot = boot[~np.isnan(boot)]
    if boot.size == 0:
        return rho, float("nan"), float("nan"), 0.0
    low, high = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2])
    return rho, float(low), float(high), boot.size / n_boot


def role_table(
    scores: np.ndarray,
    contributions: np.ndarray,
    groups: np.ndarray,
    episodes: np.ndarray,
    leaders: np.ndarray | None = None,
) -> list[dict[str, Any]]:
    """One row per role (or agent) that occurs among the live agent-steps, in increasing role order.

    :return: rows with ``group`` and the :data:`TABLE_COLUMNS`; ``leader_share`` (the share of the
        role's agent-steps, among those whose leader is known, held by the leader) is None without leaders
    """
    live, norm_s, norm_c = normalised(scores, contributions)
    steps = np.broadcast_to(episodes[:, None], live.shape)
    is_leader = known = None
    if leaders is not None and np.any(leaders >= 0):
        known = np.broadcast_to((leaders >= 0)[:, None], live.shape)
        is_leader = np.arange(live.shape[1])[None, :] == leaders[:, None]  # (T, n)
    table = []
    for group in np.unique(groups[live]):
        sel = live & (groups == group)
        share = None
        if is_leader is not None and known is not None and np.any(sel & known):
            share = float(is_leader[sel & known].mean())
        table.append({
            "group": int(group), "count": int(sel.sum()), "episodes": int(np.unique(steps[sel]).size),
            "score_norm_mean": float(norm_s[sel].mean()), "score_norm_std": float(norm_s[sel].std()),
            "contribution_norm_mean": float(norm_c[sel].mean()), "contribution_norm_std": float(norm_c[sel].std()),
            "score_mean": float(scores[sel].mean()), "contribution_mean": float(contributions[sel].mean()),
            "leader_share": share,
        })
    return table


def summarize(
    scores: np.ndarray,
    contributions: np.ndarray,
    groups: np.ndarray,
    leaders: np.ndarray | None = None,
    n_boot: int = 1000,
    level: float = 0.95,
    seed: int = 0,
    episodes: np.ndarray | None = None,
) -> dict[str, Any]:
    """The study's numbers from ``(T, n)`` scores, contributions (NaN: dead) and role / agent groups.

    :param leaders: ``(T,)`` leader index per step, ``-1`` where unknown (order game only)
    :param episodes: ``(T,)`` episode id per step, the unit of the role bootstrap; None: every step its own episode
    """
    episodes = np.arange(scores.shape[0]) if episodes is None else np.asarray(episodes)
    rho, low, high = spearman_with_ci(scores, contributions, n_boot, level, seed)
    group_rho, group_low, group_high, valid = role_spearman_with_ci(scores, contributions, groups, episodes, n_boot,
                                                                    level, seed)
    live = ~(np.isnan(scores) | np.isnan(contributions))
    summary: dict[str, Any] = {
        "n_steps": int(scores.shape[0]), "n_agents": int(scores.shape[1]), "n_agent_steps": int(live.sum()),
        "n_boot_episodes": int(np.unique(episodes[live.any(1)]).size),
        "spearman": rho, "ci": [low, high], "ci_level": level, "n_boot": n_boot,
        "groups": role_table(scores, contributions, groups, episodes, leaders),
        "group_spearman": group_rho, "group_ci": [group_low, group_high], "group_boot_valid": valid,
        "group_bootstrap": ROLE_BOOTSTRAP, "leader": None,
    }
    if leaders is not None and np.any(leaders >= 0):
        known = leaders >= 0
        is_leader = np.zeros_like(live)
        is_leader[np.flatnonzero(known), leaders[known]] = True
        others = live & ~is_leader & known[:, None]
        is_leader &= live
        top = np.nanargmax(np.where(live, contributions, -np.inf)[known], axis=1)
        top_score = np.nanargmax(np.where(live, scores, -np.inf)[known], axis=1)
        summary["leader"] = {
            "steps": int(known.sum()),
            "contribution_leader": float(contributions[is_leader].mean()),
            "contribution_others": float(contributions[others].mean()) if others.any() else float("nan"),
            "leader_top_contribution_rate": float(np.mean(top == leaders[known])),
            "score_leader": float(scores[is_leader].mean()),
            "score_others": float(scores[others].mean()) if others.any() else float("nan"),
            "leader_top_score_rate": float(np.mean(top_score == leaders[known])),
            "chance": 1.0 / scores.shape[1],
        }
    return summary


# ---------------------------------------------------------------------------------- study
@dataclass
class CreditStudy:
    """Per agent-step records of a credit study and their summary (:func:`summarize`).

    :param scores: ``(T, n)`` priority scores, NaN where the agent was dead
    :param contributions: ``(T, n)`` marginal contributions (module docstring), NaN where dead
    :param groups: ``(T, n)`` role (argmax of ``g``) or, when ``group_by == "agent"``, agent index
    :param leaders: ``(T,)`` order-game leader, ``-1`` where unknown
    :param episodes: ``(T,)`` episode id of each step (:class:`EpisodeIds`)
    :param group_by: ``"role"`` or ``"agent"``
    :param n_episodes: episodes that ended during the recording
    """

    scores: np.ndarray
    contributions: np.ndarray
    groups: np.ndarray
    leaders: np.ndarray
    episodes: np.ndarray
    group_by: str
    n_episodes: int
    n_draws: int
    summary: dict[str, Any] = field(default_factory=dict)

    def markdown(self) -> str:
        s, name = self.summary, self.group_by
        level = f"{100 * s['ci_level']:.0f}%"
        lines = [
            f"Credit assignment (paper Sec. IV-C, Fig. 4) over {s['n_steps']} steps ({self.n_episodes} episodes), "
            f"{s['n_agent_steps']} live agent-steps.",
            f"contribution: {CONTRIBUTION} (K = {self.n_draws}).",
            f"normalised: {NORMALISATION}.", "",
            f"| {name} | agent-steps | episodes | score (norm.) | contribution (norm.) | score | contribution "
            "| leader share |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for row in s["groups"]:
            share = "—" if row["leader_share"] is None else f"{row['leader_share']:.3f}"
            lines.append(
                f"| {name} {row['group']} | {row['count']} | {row['episodes']} | {row['score_norm_mean']:.3f} +/- "
                f"{row['score_norm_std']:.3f} | {row['contribution_norm_mean']:.3f} +/- "
                f"{row['contribution_norm_std']:.3f} | {row['score_mean']:.3f} | {row['contribution_mean']:.4f} "
                f"| {share} |")
        lines.append("")
        if len(s["groups"]) >= 2:
            low, high = s["group_ci"]
            lines.append(f"Across {name}s ({len(s['groups'])}): Spearman of the {name} means (score vs contribution) "
                         f"= {s['group_spearman']:.3f}, {level} CI [{low:.3f}, {high:.3f}] (bootstrap over "
                         f"{s['n_boot_episodes']} episodes, {s['n_boot']} resamples, "
                         f"{100 * s['group_boot_valid']:.0f}% with a correlation)")
        else:
            lines.append(f"Across {name}s: only one {name} occurred, no rank correlation across {name}s.")
        low, high = s["ci"]
        lines.append(f"Per step: Spearman(score, contribution) = {s['spearman']:.3f}, {level} CI "
                     f"[{low:.3f}, {high:.3f}] (bootstrap over steps, {s['n_boot']} resamples)")
        if s["leader"] is not None:
            d = s["leader"]
            lines += ["", f"order game, {d['steps']} steps: leader contribution {d['contribution_leader']:.4f} vs "
                          f"others {d['contribution_others']:.4f}; leader has the largest contribution in "
                          f"{d['leader_top_contribution_rate']:.3f} of steps and the largest score in "
                          f"{d['leader_top_score_rate']:.3f} (chance {d['chance']:.3f}); leader score "
                          f"{d['score_leader']:.3f} vs others {d['score_others']:.3f}"]
        return "\n".join(lines)

    def to_json(self) -> dict[str, Any]:
        return {"contribution": CONTRIBUTION, "normalisation": NORMALISATION, "n_draws": self.n_draws,
                "n_episodes": self.n_episodes, "group_by": self.group_by, **self.summary}


def run_credit_study(
    model: BaseAlgorithm,
    venv: VecEnv,
    n_episodes: int = 32,
    deterministic: bool = True,
    n_draws: int = 8,
    n_boot: int = 1000,
    seed: int = 0,
    value_fn: ValueFn | None = None,
) -> CreditStudy:
    """Record scores, roles, leaders and episode ids along ``n_episodes`` episodes, then the contributions and summary.

    :param value_fn: per-agent values of a joint observation; default ``model.policy.agent_values``
    :param seed: seed of the contribution noise and of both bootstraps
    :raises ValueError: the policy has no priority scores (MAPPO, IPPO, MAT, MAT-Random)
    """
    policy: Any = model.policy
    by_role = _groups_by_role(policy)
    records: dict[str, list[np.ndarray]] = {"scores": [], "groups": [], "leaders": [], "episodes": []}
    observations: dict[str, list[np.ndarray]] = {}
    numbered = EpisodeIds(venv)  # not closed here: closing would close venv, which the caller owns
    rollout = Rollout(model, numbered, n_episodes, deterministic)
    for obs, out, leaders in rollout:
        if out.scores is None:
            raise ValueError(f"the policy orders agents by {policy.order_mode!r} order and has no priority scores "
                             "(use a learned-order preset: rpmat, pmat, rpmat_fix, rpmat_random)")
        for key, value in obs.items():
            observations.setdefault(key, []).append(np.asarray(value).copy())
        records["scores"].append(out.scores.cpu().numpy())
        n = out.scores.shape[1]
        groups = out.roles.argmax(-1).cpu().numpy() if by_role and out.roles is not None else \
            np.broadcast_to(np.arange(n), out.scores.shape)
        records["groups"].append(groups)
        records["leaders"].append(np.asarray(leaders))
        records["episodes"].append(numbered.current.copy())
    obs_all = {k: np.concatenate(v) for k, v in observations.items()}  # (T, ...) over envs and steps
    alive = obs_all["alive"] > 0
    scores = np.where(alive, np.concatenate(records["scores"]), np.nan)
    groups, leader, episodes = (np.concatenate(records[k]) for k in ("groups", "leaders", "episodes"))
    contributions = marginal_contributions(value_fn or policy.agent_values, obs_all, n_draws, seed, policy.device)
    study = CreditStudy(scores, contributions, groups, leader, episodes, "role" if by_role else "agent",
                        rollout.episodes, n_draws)
    study.summary = summarize(scores, contributions, groups, leader, n_boot, seed=seed, episodes=episodes)
    return study


# ------------------------------------------------------------------------------- outputs
def plot_credit(study: CreditStudy, path: str | Path, title: str = "") -> Path:
    """Fig. 4: per role, the normalised score and contribution side by side (box, points, mean) + leader panel.

    Boxes: quartiles and 1.5 IQR whiskers; dots: the agent-steps (at most 400 per box, drawn at
    random with a fixed seed), jittered sideways; diamonds: the role means the across-role
    Spearman correlates. Tick labels give each role's agent-steps and, on the order game, the
    leader's share of them.
    """
    try:
        from matplotlib.figure import Figure  # no pyplot: leaves the user's backend alone
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch
    except ImportError:
        raise ImportError("the credit figure needs matplotlib: pip install -e .[plots]") from None
    s = study.summary
    live, norm_s, norm_c = normalised(study.scores, study.contributions)
    rows = s["groups"]
    leader = s["leader"]
    width = max(5.0, 1.4 * len(rows) + 2.5)
    ratios = [width, 3.2] if leader else [width]
    fig = Figure(figsize=(sum(ratios), 4.4))
    axes = fig.subplots(1, len(ratios), squeeze=False, width_ratios=ratios)
    ax = axes[0, 0]
    colours = {"score": "tab:blue", "contribution": "tab:orange"}
    rng = np.random.default_rng(0)
    for offset, (name, values) in zip((-0.2, 0.2), (("score", norm_s), ("contribution", norm_c))):
        data = [values[live & (study.groups == row["group"])] for row in rows]
        x = np.arange(len(rows)) + offset
        box = ax.boxplot(data, positions=x, widths=0.34, patch_artist=True, showfliers=False,
                         medianprops={"color": "black"}, zorder=1)
        for patch in box["boxes"]:
            patch.set_facecolor(colours[name])
            patch.set_alpha(0.35)
        for xi, points in zip(x, data):
            shown = points if points.size <= 400 else rng.choice(points, 400, replace=False)
            ax.scatter(xi + rng.uniform(-0.11, 0.11, shown.size), shown, s=5, color=colours[name], alpha=0.35,
                       linewidths=0, zorder=2)
        ax.scatter(x, [d.mean() for d in data], marker="D", s=36, color=colours[name], edgecolors="black", zorder=3)
    labels = []
    for row in rows:
        share = "" if row["leader_share"] is None else f"\nleader {100 * row['leader_share']:.0f}%"
        labels.append(f"{study.group_by} {row['group']}\nn={row['count']}{share}")
    ax.set_xticks(range(len(rows)), labels, fontsize=8)
    ax.set_ylabel("normalised (min-max over the study)")
    ax.set_ylim(-0.05, 1.2)  # the top strip holds the legend, clear of the data
    ax.set_yticks(np.linspace(0.0, 1.0, 6))
    handles: list[Any] = [Patch(color=c, alpha=0.6, label=n) for n, c in colours.items()]
    handles.append(Line2D([], [], marker="D", color="grey", markeredgecolor="black", linestyle="", label="mean"))
    ax.legend(handles=handles, loc="upper center", ncol=3, fontsize=8, framealpha=0.9)
    group_low, group_high = s["group_ci"]
    low, high = s["ci"]
    ax.set_title(f"{study.group_by} means: Spearman {s['group_spearman']:.2f} [{group_low:.2f}, {group_high:.2f}]"
                 f"   per step: {s['spearman']:.2f} [{low:.2f}, {high:.2f}]", fontsize=9)
    if leader:
        known = study.leaders >= 0
        is_leader = np.zeros_like(live)
        is_leader[np.flatnonzero(known), study.leaders[known]] = True
        lax = axes[0, 1]
        lax.boxplot([study.contributions[live & is_leader], study.contributions[live & ~is_leader & known[:, None]]],
                    showfliers=False)
        lax.set_xticks([1, 2], ["leader", "others"])
        lax.set_ylabel("contribution |dV_team| (raw)")
        lax.set_title(f"leader largest in {leader['leader_top_contribution_rate']:.2f} of steps", fontsize=9)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return Path(path)


def write_role_table(study: CreditStudy, path: str | Path) -> Path:
    """The per-role table as CSV: one row per role (``group_by`` names the first column), :data:`TABLE_COLUMNS`."""
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow([study.group_by, *TABLE_COLUMNS])
        for row in study.summary["groups"]:
            writer.writerow([row["group"], *("" if row[k] is None else f"{row[k]:.6g}" for k in TABLE_COLUMNS)])
    return Path(path)


def _finite(value: Any) -> Any:
    """NaN -> None, so that the JSON is standard (``json.dumps`` would write ``NaN``)."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return None if isinstance(value, float) and not np.isfinite(value) else value


def save_credit_study(study: CreditStudy, folder: str | Path, title: str = "") -> dict[str, Path]:
    """Write ``credit.json`` (summary and definitions), ``credit.csv`` (per role), ``credit.npz`` (per agent-step
    records: scores, contributions, groups, leaders, episodes) and ``credit.png`` (Fig. 4)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {"json": folder / "credit.json", "csv": folder / "credit.csv", "npz": folder / "credit.npz",
             "png": folder / "credit.png"}
    paths["json"].write_text(json.dumps(_finite(study.to_json()), indent=2) + "\n")
    write_role_table(study, paths["csv"])
    np.savez_compressed(paths["npz"], scores=study.scores, contributions=study.contributions, groups=study.groups,
                        leaders=study.leaders, episodes=study.episodes)
    plot_credit(study, paths["png"], title)
    return paths
