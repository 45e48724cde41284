"""Credit-assignment study (paper Section IV-C, Fig. 4): do the priority scores track marginal contributions?

``evaluate.py <run> --credit`` runs evaluation episodes through :meth:`RPMATPolicy.act` and
records, at every step and for every live agent ``i``:

* its priority score ``S_i`` (RGCA, Eq 8-10; PMAT's observation scorer for ``pmat``);
* its role: the argmax of its role vector ``g_i`` (``rpmat``, ``rpmat_fix``, and
  ``rpmat_random`` when sampling); presets without role vectors group by agent index;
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

What is reported (:meth:`CreditStudy.markdown`, :func:`plot_credit`):

* the Spearman rank correlation between scores and contributions over all live agent-steps,
  with a percentile bootstrap confidence interval that resamples whole steps (all agents of a
  step together), 1000 resamples at 95 % by default;
* per role: the mean (and std) of the *min-max normalised* score and contribution, each
  normalised as ``(x - min) / (max - min)`` over all live agent-steps of the study, so both lie
  in [0, 1] and share Fig. 4's axis; and the Spearman correlation of the role means;
* on the order game (``info["leader"]``): the leader's mean contribution against the other
  agents', and how often the leader has the largest contribution (chance ``1/n``). Only the
  leader sees the target, so a value that learned the game must depend on the leader most.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecEnv

from sb3_rpmat.common.rollout import Rollout

TensorDict = dict[str, th.Tensor]
ValueFn = Callable[[TensorDict], th.Tensor]

CONTRIBUTION = ("mean over K noise draws of |V_team(o) - V_team(o with agent i's local features replaced by "
                "N(mu_i, sigma_i^2) noise)|; V_team = mean per-agent value over live agents; mu_i, sigma_i = "
                "per-feature mean/std of agent i's local features over the recorded steps; agent-id columns kept")
NORMALISATION = "min-max over all live agent-steps of the study: (x - min) / (max - min)"


# ------------------------------------------------------------------------------ recording
def _groups_by_role(policy: Any, deterministic: bool) -> bool:
    """Whether the policy's role vectors name a role (else agents are grouped by index)."""
    mode = getattr(policy, "role_mode", "none")
    return mode in ("learned", "agent_id") or (mode == "random" and not deterministic)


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


def summarize(
    scores: np.ndarray,
    contributions: np.ndarray,
    groups: np.ndarray,
    leaders: np.ndarray | None = None,
    n_boot: int = 1000,
    level: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """The study's numbers from ``(T, n)`` scores, contributions (NaN: dead) and role / agent groups.

    :param leaders: ``(T,)`` leader index per step, ``-1`` where unknown (order game only)
    """
    rho, low, high = spearman_with_ci(scores, contributions, n_boot, level, seed)
    live = ~(np.isnan(scores) | np.isnan(contributions))
    norm_s, norm_c = min_max(np.where(live, scores, np.nan)), min_max(np.where(live, contributions, np.nan))
    table = []
    for group in np.unique(groups[live]):
        sel = live & (groups == group)
        table.append({
            "group": int(group), "count": int(sel.sum()),
            "score_norm_mean": float(norm_s[sel].mean()), "score_norm_std": float(norm_s[sel].std()),
            "contribution_norm_mean": float(norm_c[sel].mean()), "contribution_norm_std": float(norm_c[sel].std()),
            "score_mean": float(scores[sel].mean()), "contribution_mean": float(contributions[sel].mean()),
        })
    group_rho = float("nan")
    if len(table) >= 2:
        means = np.array([[row["score_norm_mean"], row["contribution_norm_mean"]] for row in table])
        group_rho = float(_row_spearman(means[None, :, 0], means[None, :, 1])[0])
    summary: dict[str, Any] = {
        "n_steps": int(scores.shape[0]), "n_agents": int(scores.shape[1]), "n_agent_steps": int(live.sum()),
        "spearman": rho, "ci": [low, high], "ci_level": level, "n_boot": n_boot, "groups": table,
        "group_spearman": group_rho, "leader": None,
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
    :param group_by: ``"role"`` or ``"agent"``
    """

    scores: np.ndarray
    contributions: np.ndarray
    groups: np.ndarray
    leaders: np.ndarray
    group_by: str
    n_episodes: int
    n_draws: int
    summary: dict[str, Any] = field(default_factory=dict)

    def markdown(self) -> str:
        s = self.summary
        low, high = s["ci"]
        lines = [
            f"Credit assignment (paper Sec. IV-C, Fig. 4) over {s['n_steps']} steps ({self.n_episodes} episodes), "
            f"{s['n_agent_steps']} live agent-steps.",
            f"contribution: {CONTRIBUTION} (K = {self.n_draws}).",
            f"normalised: {NORMALISATION}.", "",
            f"Spearman(score, contribution) = {s['spearman']:.3f}, {100 * s['ci_level']:.0f}% CI "
            f"[{low:.3f}, {high:.3f}] (bootstrap over steps, {s['n_boot']} resamples)", "",
            f"| {self.group_by} | agent-steps | score (norm.) | contribution (norm.) | score | contribution |",
            "|---|---|---|---|---|---|",
        ]
        for row in s["groups"]:
            lines.append(
                f"| {self.group_by} {row['group']} | {row['count']} | {row['score_norm_mean']:.3f} +/- "
                f"{row['score_norm_std']:.3f} | {row['contribution_norm_mean']:.3f} +/- "
                f"{row['contribution_norm_std']:.3f} | {row['score_mean']:.3f} | {row['contribution_mean']:.4f} |")
        if len(s["groups"]) >= 2:
            lines += ["", f"Spearman of the {self.group_by} means (score vs contribution): {s['group_spearman']:.3f}"]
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
    """Record scores, roles and leaders along ``n_episodes`` episodes, then the contributions and the summary.

    :param value_fn: per-agent values of a joint observation; default ``model.policy.agent_values``
    :raises ValueError: the policy has no priority scores (MAPPO, IPPO, MAT, MAT-Random)
    """
    policy: Any = model.policy
    by_role = _groups_by_role(policy, deterministic)
    records: dict[str, list[np.ndarray]] = {"scores": [], "groups": [], "leaders": []}
    observations: dict[str, list[np.ndarray]] = {}
    rollout = Rollout(model, venv, n_episodes, deterministic)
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
    obs_all = {k: np.concatenate(v) for k, v in observations.items()}  # (T, ...) over envs and steps
    alive = obs_all["alive"] > 0
    scores = np.where(alive, np.concatenate(records["scores"]), np.nan)
    groups, leader = np.concatenate(records["groups"]), np.concatenate(records["leaders"])
    contributions = marginal_contributions(value_fn or policy.agent_values, obs_all, n_draws, seed, policy.device)
    study = CreditStudy(scores, contributions, groups, leader, "role" if by_role else "agent", rollout.episodes,
                        n_draws)
    study.summary = summarize(scores, contributions, groups, leader, n_boot, seed=seed)
    return study


# ------------------------------------------------------------------------------- outputs
def plot_credit(study: CreditStudy, path: str | Path, title: str = "") -> Path:
    """Fig. 4: per role, box plots of the normalised score and contribution side by side (+ leader panel)."""
    try:
        from matplotlib.figure import Figure  # no pyplot: leaves the user's backend alone
        from matplotlib.patches import Patch
    except ImportError:
        raise ImportError("the credit figure needs matplotlib: pip install -e .[plots]") from None
    live = ~(np.isnan(study.scores) | np.isnan(study.contributions))
    norm_s, norm_c = min_max(np.where(live, study.scores, np.nan)), min_max(study.contributions)
    groups = [row["group"] for row in study.summary["groups"]]
    leader = study.summary["leader"]
    width = max(4.5, 1.3 * len(groups) + 2)
    ratios = [width, 3.2] if leader else [width]
    fig = Figure(figsize=(sum(ratios), 4.0))
    axes = fig.subplots(1, len(ratios), squeeze=False, width_ratios=ratios)
    ax = axes[0, 0]
    colours = {"score": "tab:blue", "contribution": "tab:orange"}
    for offset, (name, values) in zip((-0.2, 0.2), (("score", norm_s), ("contribution", norm_c))):
        data = [values[live & (study.groups == g)] for g in groups]
        box = ax.boxplot(data, positions=np.arange(len(groups)) + offset, widths=0.35, patch_artist=True,
                         showfliers=False, medianprops={"color": "black"})
        for patch in box["boxes"]:
            patch.set_facecolor(colours[name])
            patch.set_alpha(0.7)
    ax.set_xticks(range(len(groups)), [f"{study.group_by} {g}" for g in groups])
    ax.set_ylabel("normalised (min-max)")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(handles=[Patch(color=c, alpha=0.7, label=n) for n, c in colours.items()], loc="upper right", fontsize=8)
    low, high = study.summary["ci"]
    ax.set_title(f"Spearman {study.summary['spearman']:.2f} [{low:.2f}, {high:.2f}]", fontsize=10)
    if leader:
        known = study.leaders >= 0
        is_leader = np.zeros_like(live)
        is_leader[np.flatnonzero(known), study.leaders[known]] = True
        lax = axes[0, 1]
        lax.boxplot([study.contributions[live & is_leader], study.contributions[live & ~is_leader & known[:, None]]],
                    showfliers=False)
        lax.set_xticks([1, 2], ["leader", "others"])
        lax.set_ylabel("contribution |dV_team|")
        lax.set_title(f"leader largest {leader['leader_top_contribution_rate']:.2f}", fontsize=10)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return Path(path)


def _finite(value: Any) -> Any:
    """NaN -> None, so that the JSON is standard (``json.dumps`` would write ``NaN``)."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return None if isinstance(value, float) and not np.isfinite(value) else value


def save_credit_study(study: CreditStudy, folder: str | Path, title: str = "") -> dict[str, Path]:
    """Write ``credit.json`` (summary and definitions), ``credit.npz`` (per agent-step records) and ``credit.png``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {"json": folder / "credit.json", "npz": folder / "credit.npz", "png": folder / "credit.png"}
    paths["json"].write_text(json.dumps(_finite(study.to_json()), indent=2) + "\n")
    np.savez_compressed(paths["npz"], scores=study.scores, contributions=study.contributions, groups=study.groups,
                        leaders=study.leaders)
    plot_credit(study, paths["png"], title)
    return paths
