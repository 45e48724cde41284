"""RPMAT: PPO with an order-ranking loss and role regularisers (paper Section III-D).

The total loss (Eq 15) per minibatch is::

    L = L_dec + vf_coef * L_enc - ent_coef * H(actions) - order_ent_coef * H(order)
        + rank_coef * L_rank + distinct_coef * L_distinct + consist_coef * L_consist
        + balance_coef * L_balance - role_info_coef * I(role; agent-step)

* ``L_dec`` (Eq 4): PPO clip with one ratio *per agent*, each agent's action re-scored in the
  stored order with its predecessors' stored actions, and that agent's GAE advantage;
* ``L_enc`` (Eq 3): per-agent value loss (optionally clipped, Huber, on normalised targets);
* ``L_rank`` (Eq 13): PPO clip on the ratio of Plackett-Luce probabilities of the stored order
  (of its first ``rank_places`` places where the policy sets it), with the global advantage (mean
  over alive agents of their normalised advantages);
* ``L_distinct`` / ``L_consist`` (Eq 6, 7, 14): the role encoder's regularisers (Eq 6 in the
  ``distinct_form`` chosen, Eq 7 over alive agents), and ``L_balance``: the batch's role usage
  against uniform usage (:mod:`sb3_rpmat.nn.role_encoder`); ``I``: the mutual information between
  the role and the alive agent-step under the noise-free role distributions, ``H(E p) - E H(p)``,
  which Gumbel noise cannot raise (constant logits give 0).

With ``order_entropy_target`` the order's entropy bonus weight ``order_ent_coef`` is learned, as
SAC learns its temperature: after each update ``log(order_ent_coef)`` moves by the gap between the
target share of ``log m!`` (``m`` living agents) and the share averaged over the update's
minibatches, so the bonus holds the orders from collapsing below the target and vanishes above it.

Presets (MAT, PMAT, ablations) switch terms off through the policy: a fixed or uniformly random
order has no rank loss, a policy without a role encoder has no role losses.

The rollout loop (``collect_rollouts``, storing the sampled order and the role memory) is
:class:`~sb3_rpmat.rollout.RolloutMixin`, which ``RPMAT`` inherits.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, cast

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import explained_variance, obs_as_tensor

from sb3_rpmat.buffers import RPMATRolloutBuffer, RPMATRolloutSamples
from sb3_rpmat.common.kernels import native_kernels
from sb3_rpmat.common.spaces import alive_mean
from sb3_rpmat.nn.role_encoder import DISTINCT_FORMS, role_information
from sb3_rpmat.policies import RPMATPolicy, TensorDict
from sb3_rpmat.role_memory import RoleMemory
from sb3_rpmat.rollout import RolloutMixin

#: ``RPMAT(rank_advantage=...)``: the rank loss's per-step advantage, centred over the rollout or as it is
RANK_ADVANTAGES = ("centred", "raw")


class RPMAT(RolloutMixin, PPO):
    """Role-Guided Prioritized Multi-Agent Transformer, trained with PPO.

    Paper: "RPMAT: Role-Guided Prioritized Multi-Agent Transformer for Dynamic Action Ordering".
    Takes every :class:`~stable_baselines3.PPO` argument, plus:

    :param rank_coef: ``lambda_Rank`` (Eq 15), weight of the order-ranking loss (Eq 13)
    :param distinct_coef: ``lambda_dist`` (Eq 14), weight of the distinct-role loss (Eq 6)
    :param distinct_form: ``"paper"`` (default): Eq 6 as written (on unit prototypes a function of
        their centroid only, so duplicated prototypes can minimise it); ``"uniformity"``:
        ``log mean exp(-t ||z_j - z_l||^2)`` over prototype pairs, which duplicated prototypes cannot
        minimise; see :mod:`sb3_rpmat.nn.role_encoder`
    :param consist_coef: ``lambda_consist`` (Eq 14), weight of the temporal-consistency loss (Eq 7)
    :param balance_coef: weight of the role-usage balance loss, ``KL(mean role distribution ||
        uniform)`` over the minibatch's alive agent-steps
    :param order_ent_coef: weight of the order entropy bonus (with ``order_entropy_target``: its
        starting value, 0 meaning 1e-3)
    :param order_entropy_target: a share of ``log m!`` that the order's entropy is held above by a
        learned ``order_ent_coef`` (module docstring); ``None``: a fixed ``order_ent_coef``
    :param role_info_coef: weight of the role information bonus ``I = H(E p) - E H(p)`` over the
        minibatch's alive agent-steps, ``p`` the noise-free role distribution
    :param clip_range_rank: clip range of the rank ratio, one ratio over the whole order
        (``None``: same as ``clip_range``)
    :param rank_advantage: the advantage of Eq 13, one per step: ``"centred"`` (default): the
        step's team advantage (the mean over its alive agents of the normalised per-agent
        advantages) minus the rollout's mean of it; ``"raw"``: the team advantage as it is. The
        per-agent advantages are normalised over alive agent-steps, so where agents die (SMAX)
        the steps' team advantages do not average to 0: steps with few agents left weigh as much
        as full ones and tend to have low advantages. A negative mean lowers the probability of
        every sampled order, which with n! orders and a few thousand samples acts as an order
        entropy bonus: measured on SMAX 3s5z_vs_3s6z (``"raw"``), the scores fell into the
        sigmoid's flat end (mean 0.001) and the orders stayed uniform for 1M steps. Where every
        agent stays alive (MaMuJoCo) the mean is already 0 and the two agree.
    :param normalize_values: train the value head on running-normalised targets (MAT's ValueNorm:
        each minibatch's returns update the statistics right before they normalise that
        minibatch's targets)
    :param huber_delta: Huber loss threshold for the value loss (``None``: squared error)

    Every default is the ``rpmat`` preset's default section (``hyperparams/rpmat.yml`` over
    ``hyperparams/transformer.yml``: MAT's MA-MuJoCo settings), so ``RPMAT("MultiInputPolicy",
    env)`` trains what ``make_model("rpmat", env)`` does; the presets' per-env sections set each
    benchmark's own. With a ``BatchedSubprocVecEnv`` of several env groups the policy acts for one
    group's envs while the others step (same transitions, less waiting).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "RPMATPolicy": RPMATPolicy,
        "MultiInputPolicy": RPMATPolicy,
    }
    policy: RPMATPolicy
    rollout_buffer: RPMATRolloutBuffer
    #: compute :attr:`first_minibatch_deviation` in :meth:`train` (off by default: it costs a little per update)
    measure_first_minibatch: ClassVar[bool] = False

    def __init__(
        self,
        policy: str | type[RPMATPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 5e-5,
        n_steps: int = 500,
        batch_size: int = 100,
        n_epochs: int = 10,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        clip_range: float | Schedule = 0.05,
        clip_range_vf: float | Schedule | None = None,
        normalize_advantage: bool = True,
        ent_coef: float = 0.001,
        vf_coef: float = 1.0,
        max_grad_norm: float = 0.5,
        rank_coef: float = 1.0,
        distinct_coef: float = 0.01,
        consist_coef: float = 0.01,
        balance_coef: float = 0.01,
        distinct_form: str = "paper",
        order_ent_coef: float = 0.0,
        order_entropy_target: float | None = 0.5,
        role_info_coef: float = 0.0,
        clip_range_rank: float | None = 0.2,
        rank_advantage: str = "centred",
        normalize_values: bool = True,
        huber_delta: float | None = 10.0,
        **kwargs: Any,
    ) -> None:
        for name, value in (("rank_coef", rank_coef), ("distinct_coef", distinct_coef),
                            ("consist_coef", consist_coef), ("balance_coef", balance_coef),
                            ("order_ent_coef", order_ent_coef), ("role_info_coef", role_info_coef)):
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if distinct_form not in DISTINCT_FORMS:
            raise ValueError(f"distinct_form must be one of {DISTINCT_FORMS}, got {distinct_form!r}")
        if clip_range_rank is not None and clip_range_rank <= 0:
            raise ValueError(f"clip_range_rank must be > 0 (or None: clip_range), got {clip_range_rank}")
        if rank_advantage not in RANK_ADVANTAGES:
            raise ValueError(f"rank_advantage must be one of {RANK_ADVANTAGES}, got {rank_advantage!r}")
        self.rank_coef = rank_coef
        self.distinct_coef = distinct_coef
        self.consist_coef = consist_coef
        self.balance_coef = balance_coef
        self.distinct_form = distinct_form
        if order_entropy_target is not None and not 0.0 < order_entropy_target < 1.0:
            raise ValueError(f"order_entropy_target is a share of log n!, in (0, 1), got {order_entropy_target}")
        self.order_entropy_target = order_entropy_target
        if order_entropy_target is not None and order_ent_coef == 0:
            order_ent_coef = 1e-3
        self.order_ent_coef = order_ent_coef
        self.role_info_coef = role_info_coef
        self.clip_range_rank = clip_range_rank
        self.rank_advantage = rank_advantage
        self.normalize_values = normalize_values
        self.huber_delta = huber_delta
        self._role_memory: RoleMemory | None = None  # what the policy's role encoder carries between steps
        #: max |ratio - 1| (and |value change|) on the first minibatch of the last train() call, where
        #: :attr:`measure_first_minibatch` asks for it (the tests do: acting and training must agree)
        self.first_minibatch_deviation: dict[str, float] = {}
        super().__init__(
            policy, env, learning_rate=learning_rate, n_steps=n_steps, batch_size=batch_size,
            n_epochs=n_epochs, gamma=gamma, gae_lambda=gae_lambda, clip_range=clip_range,
            clip_range_vf=clip_range_vf, normalize_advantage=normalize_advantage, ent_coef=ent_coef,
            vf_coef=vf_coef, max_grad_norm=max_grad_norm, **kwargs,
        )

    def _setup_model(self) -> None:
        super()._setup_model()
        if not isinstance(self.policy, RPMATPolicy):
            raise TypeError(f"RPMAT trains an RPMATPolicy, got {type(self.policy).__name__}")
        self.rollout_buffer = RPMATRolloutBuffer(
            self.n_steps,
            self.observation_space,  # type: ignore[arg-type]
            self.action_space,
            device=self.device,
            gamma=self.gamma,
            gae_lambda=self.gae_lambda,
            n_envs=self.n_envs,
            role_memory=self.policy.memory_kind,
            history_len=self.policy.history_len,
            role_hidden=self.policy.role_hidden,
            role_dim=self.policy.role_noise_dim,
        )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_role_memory", "_liveness"]

    def _setup_learn(self, total_timesteps: int, callback: Any = None, reset_num_timesteps: bool = True,
                     tb_log_name: str = "run", progress_bar: bool = False) -> tuple[int, BaseCallback]:
        restart = reset_num_timesteps or self._last_obs is None
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if restart or self._role_memory is None:
            obs = cast(TensorDict, obs_as_tensor(self._last_obs, self.device))["obs"]  # type: ignore[arg-type]
            starts = th.ones(obs.shape[0], dtype=th.bool, device=self.device)
            self._role_memory = self.policy.advance_memory(None, obs, starts)
        return result

    # update ------------------------------------------------------------------------------------
    def _value_loss(self, values: th.Tensor, old: th.Tensor, target: th.Tensor, clip_vf: float | None) -> th.Tensor:
        """Element-wise Eq 3 term on normalised values, with optional clipping around the old ones."""
        if clip_vf is not None:
            values = old + (values - old).clamp(-clip_vf, clip_vf)
        if self.huber_delta is not None:
            return F.huber_loss(values, target, reduction="none", delta=self.huber_delta)
        return (values - target).pow(2)

    def compute_losses(
        self,
        batch: RPMATRolloutSamples,
        clip: float,
        clip_vf: float | None,
        clip_rank: float,
        rollout_value_stats: tuple[th.Tensor, th.Tensor] | None = None,
        deviations: bool = False,
        rank_baseline: float = 0.0,
    ) -> dict[str, th.Tensor]:
        """Every term of Eq 15 on one minibatch, plus diagnostics; ``"loss"`` is the total.

        Terms a preset does not have (no learned order: no ``rank``; no role encoder: no role
        losses) are absent from the dict.

        :param rollout_value_stats: the value normaliser's ``(mean, var)`` when the rollout was
            collected, for the ``max_value_dev`` diagnostic once minibatch updates moved them
            (``None``: the current statistics)
        :param deviations: also the ``max_*`` deviations of the ratios and values from the rollout's
            (what :attr:`first_minibatch_deviation` reports; training asks for them on its first minibatch)
        :param rank_baseline: subtracted from every step's team advantage in the rank loss (training
            passes :meth:`rank_baseline` of the rollout)
        """
        policy = self.policy
        if policy.role_encoder is None:
            return self._losses(batch, clip, clip_vf, clip_rank, rollout_value_stats, deviations, rank_baseline)
        with policy.role_encoder.shared_prototypes():  # the role logits and L_distinct: one prototype graph
            return self._losses(batch, clip, clip_vf, clip_rank, rollout_value_stats, deviations, rank_baseline)

    def rank_baseline(self, buffer: Any) -> float:
        """What the rank loss subtracts from the team advantages of ``buffer``'s (normalised) rollout:
        their mean over the rollout's steps with ``rank_advantage="centred"`` where some agent left
        during the rollout, else 0."""
        alive = buffer.observations["alive"]  # (T, E, n)
        if self.rank_advantage == "raw" or not self.policy.learns_order or (alive > 0.5).all():
            return 0.0  # every agent in at every step: the advantages' normalisation made the mean 0 already
        has_alive = alive.sum(-1) > 0
        team = alive_mean(buffer.agent_advantages, alive)  # (T, E)
        return float(team[has_alive].mean()) if has_alive.any() else 0.0

    def _losses(
        self,
        batch: RPMATRolloutSamples,
        clip: float,
        clip_vf: float | None,
        clip_rank: float,
        rollout_value_stats: tuple[th.Tensor, th.Tensor] | None,
        deviations: bool,
        rank_baseline: float = 0.0,
    ) -> dict[str, th.Tensor]:
        policy = self.policy
        ev = policy.evaluate(batch.observations, batch.actions, batch.orders, batch.role_memory,
                             role_noise=batch.role_noise, order_entropy_grad=self.order_ent_coef != 0)
        alive = batch.observations["alive"]  # (B, n)
        n_alive = alive.sum().clamp_min(1.0)
        adv = batch.agent_advantages  # (B, n)
        out: dict[str, th.Tensor] = {}

        # Eq 4: one clipped ratio per agent, with that agent's advantage
        log_ratio = ev.agent_log_probs - batch.old_agent_log_probs
        ratio = log_ratio.exp()
        surrogate = th.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv)
        out["policy_loss"] = -(surrogate * alive).sum() / n_alive
        # Eq 3: per-agent value loss on normalised targets
        norm = policy.value_norm
        old_values = norm.normalize(batch.old_agent_values)
        value_terms = self._value_loss(ev.agent_values, old_values, norm.normalize(batch.agent_returns), clip_vf)
        out["value_loss"] = (value_terms * alive).sum() / n_alive
        out["entropy"] = (ev.agent_entropy * alive).sum() / n_alive
        loss = out["policy_loss"] + self.vf_coef * out["value_loss"] - self.ent_coef * out["entropy"]

        order_log_ratio = ev.order_log_prob - batch.old_order_log_probs
        if policy.learns_order:
            # Eq 13: PPO clip on the stored order's Plackett-Luce probability, global advantage
            team_adv = alive_mean(adv, alive)  # (B,)
            if rank_baseline:
                team_adv = (team_adv - rank_baseline) * (alive.sum(-1) > 0)
            order_ratio = order_log_ratio.exp()
            clipped = order_ratio.clamp(1 - clip_rank, 1 + clip_rank)
            out["rank_loss"] = -th.min(order_ratio * team_adv, clipped * team_adv).mean()
            out["order_entropy"] = ev.order_entropy.mean()
            loss = loss + self.rank_coef * out["rank_loss"] - self.order_ent_coef * out["order_entropy"]
            with th.no_grad():
                ordered = ev.order_max_entropy > 1e-6  # rows with at least two living agents
                share = ev.order_entropy[ordered] / ev.order_max_entropy[ordered]
                out["order_entropy_share"] = share.mean() if len(share) else ev.order_entropy.new_tensor(1.0)
            with th.no_grad():
                out["order_clip_fraction"] = ((order_ratio - 1).abs() > clip_rank).float().mean()
        if policy.role_encoder is not None and ev.roles is not None:
            # Eq 14: L_Role = lambda_dist * L_distinct + lambda_consist * L_consist, plus the usage balance
            out["distinct_loss"] = policy.role_encoder.distinct_loss(self.distinct_form)
            out["consist_loss"], balance = policy.role_encoder.usage_losses(ev.roles, alive, self.balance_coef != 0)
            loss = loss + self.distinct_coef * out["distinct_loss"] + self.consist_coef * out["consist_loss"]
            if balance is not None:
                out["balance_loss"] = balance
                loss = loss + self.balance_coef * balance
            if self.role_info_coef:
                out["role_info"] = role_information(ev.roles.logits, alive)
                loss = loss - self.role_info_coef * out["role_info"]
        out["loss"] = loss  # Eq 15
        with th.no_grad():
            out["approx_kl"] = (((ratio - 1) - log_ratio) * alive).sum() / n_alive
            out["clip_fraction"] = (((ratio - 1).abs() > clip).float() * alive).sum() / n_alive
            if deviations:
                out["max_action_ratio_dev"] = ((ratio - 1).abs() * alive).max()
                out["max_order_ratio_dev"] = (order_log_ratio.exp() - 1).abs().max()
                at_rollout = old_values if rollout_value_stats is None else norm.normalize(
                    batch.old_agent_values, *rollout_value_stats
                )
                out["max_value_dev"] = (ev.agent_values - at_rollout).abs().max()
        return out

    def _adapt_order_ent_coef(self, share: float) -> None:
        """``log(order_ent_coef) += target - share``: up while the orders are sharper than the
        target, down while they are flatter (kept within [1e-5, 10])."""
        assert self.order_entropy_target is not None
        log_coef = math.log(self.order_ent_coef) + (self.order_entropy_target - share)
        self.order_ent_coef = float(min(max(math.exp(log_coef), 1e-5), 10.0))

    def _update_learning_rate(self, optimizers: Any) -> None:
        """SB3's update, then each parameter group's ``lr_scale`` (the order's own learning rate)."""
        super()._update_learning_rate(optimizers)
        for optimizer in optimizers if isinstance(optimizers, list) else [optimizers]:
            for group in optimizer.param_groups:
                group["lr"] = group["lr"] * group.get("lr_scale", 1.0)

    def train(self) -> None:
        """Several epochs of minibatch updates on the rollout (Eq 15), with the kernels acting uses."""
        with native_kernels():
            self._train()

    def _train(self) -> None:
        policy = self.policy
        policy.set_training_mode(True)
        self._update_learning_rate(policy.optimizer)
        clip = float(self.clip_range(self._current_progress_remaining))  # type: ignore[operator]
        progress = self._current_progress_remaining
        clip_vf = None if self.clip_range_vf is None else float(self.clip_range_vf(progress))  # type: ignore[operator]
        clip_rank = clip if self.clip_range_rank is None else float(self.clip_range_rank)
        buffer = self.rollout_buffer
        if self.normalize_advantage:
            buffer.normalize_advantages()
        rank_baseline = self.rank_baseline(buffer)
        logs: dict[str, list[float]] = {}
        self.first_minibatch_deviation = {}
        continue_training = True
        rollout_stats = policy.value_norm.stats()
        for epoch in range(self.n_epochs):
            for batch in buffer.get(self.batch_size):
                if self.normalize_values:  # MAT: the targets' statistics first, then normalise with them
                    policy.value_norm.update(batch.agent_returns[batch.observations["alive"] > 0.5])
                first = self.measure_first_minibatch and not self.first_minibatch_deviation
                losses = self.compute_losses(batch, clip, clip_vf, clip_rank, rollout_stats, deviations=first,
                                             rank_baseline=rank_baseline)
                if first:
                    self.first_minibatch_deviation = {
                        "action_ratio": float(losses["max_action_ratio_dev"]),
                        "order_ratio": float(losses["max_order_ratio_dev"]),
                        "value": float(losses["max_value_dev"]),
                    }
                for name, value in losses.items():
                    if not name.startswith("max_"):
                        logs.setdefault(name, []).append(float(value.detach()))
                approx_kl = float(losses["approx_kl"])
                if self.target_kl is not None and approx_kl > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(f"Early stopping at epoch {epoch} due to reaching max kl: {approx_kl:.2f}")
                    break
                policy.optimizer.zero_grad()
                losses["loss"].backward()
                norm = float(th.nn.utils.clip_grad_norm_(policy.parameters(), self.max_grad_norm))
                logs.setdefault("grad_norm", []).append(norm)  # before the clip
                logs.setdefault("grad_clipped_share", []).append(float(norm > self.max_grad_norm))
                policy.optimizer.step()
            self._n_updates += 1
            if not continue_training:
                break

        alive = buffer.observations["alive"] > 0.5
        logs["entropy_loss"] = [-v for v in logs.pop("entropy", [])]
        if self.policy.learns_order:
            logs["rank_baseline"] = [rank_baseline]
            if self.order_entropy_target is not None and logs.get("order_entropy_share"):
                self._adapt_order_ent_coef(float(np.mean(logs["order_entropy_share"])))
            logs["order_ent_coef"] = [self.order_ent_coef]
        for name, values in logs.items():
            self.logger.record(f"train/{name}", float(np.mean(values)))
        self.logger.record(
            "train/explained_variance",
            explained_variance(buffer.agent_values[alive].ravel(), buffer.agent_returns[alive].ravel()),
        )
        if hasattr(policy.decoder.action_head, "log_std"):
            self.logger.record("train/std", float(policy.decoder.action_head.log_std.detach().exp().mean()))
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip)
        if clip_vf is not None:
            self.logger.record("train/clip_range_vf", clip_vf)
