"""RPMATPolicy: the Role-Guided Prioritized Multi-Agent Transformer as an SB3 policy.

Paper: "RPMAT: Role-Guided Prioritized Multi-Agent Transformer for Dynamic Action Ordering".
One forward pass at rollout time:

1. :class:`~sb3_rpmat.nn.encoder.MATEncoder`: observations -> ``o_hat`` and per-agent values (Eq 3);
2. roles ``g``: the :class:`~sb3_rpmat.nn.role_encoder.RoleEncoder` over each agent's history
   (Eq 5), or one of the ablations' stand-ins;
3. priority scores ``S``: :class:`~sb3_rpmat.nn.rgca.RGCA` (Eq 8-10), or PMAT's observation MLP;
4. an order ``sigma`` from Plackett-Luce over logits of ``S`` (Eq 11; ``score_form``, :mod:`sb3_rpmat.nn.rgca`);
5. actions from :class:`~sb3_rpmat.nn.decoder.OrderedDecoder` in that order (Eq 12), each token
   saying which agent took the action before (``tokens``).

Agents that have left the episode (``alive`` 0) are ordered after the living, contribute no
factor to the order's probability or entropy, and are no keys of RGCA's attention.

MAT, MAT-Random, PMAT, RPMAT-Fix and RPMAT-Random are settings of ``order`` and ``roles``
(see :mod:`sb3_rpmat.presets`). The policy works with plain SB3 for acting (``PPO.load(path)``
then ``predict``); training needs :class:`sb3_rpmat.RPMAT`, which stores the sampled order.
"""

from __future__ import annotations

import inspect
from typing import Any, NamedTuple, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule

from sb3_rpmat.common.action_distributions import sample_gumbel
from sb3_rpmat.common.kernels import adam_kwargs, native_kernels
from sb3_rpmat.common.spaces import alive_mean, env_actions, joint_space_dims
from sb3_rpmat.common.value_norm import ValueNormalizer
from sb3_rpmat.nn.decoder import OrderedDecoder
from sb3_rpmat.nn.encoder import MATEncoder
from sb3_rpmat.nn.init import mat_init_
from sb3_rpmat.nn.rgca import RGCA, SCORE_FORMS, ObservationScorer, order_logits, priority_scores
from sb3_rpmat.nn.role_encoder import ROLE_ASSIGN, RoleEncoder, RoleOutput
from sb3_rpmat.plackett_luce import PlackettLuce
from sb3_rpmat.role_memory import RoleBatch, RoleMemory, memory_type

ORDER_MODES = ("learned", "fixed", "random")
ROLE_MODES = ("learned", "agent_id", "random", "none")
#: what a decoder token says of the agent that acted before: nothing (MAT's action-only token),
#: its encoder features ``o_hat``, or those and its role vector ``g``
TOKEN_MODES = ("action", "agent", "agent_role")
#: what ``RPMATPolicy(sample_when_greedy=...)`` may keep sampled while the actions are greedy
GREEDY_SAMPLED = ("order", "roles")
TensorDict = dict[str, th.Tensor]


class ActOutput(NamedTuple):
    """What one rollout step produces (all agent-indexed)."""

    actions: th.Tensor  # (batch, n) long or (batch, n, A)
    agent_log_probs: th.Tensor  # (batch, n)
    agent_values: th.Tensor  # (batch, n), denormalised
    order: th.Tensor  # (batch, n): order[:, k] = agent acting at position k
    order_log_prob: th.Tensor  # (batch,)
    role_noise: th.Tensor | None  # (batch, n, n_roles): Gumbel noise or random roles, to replay
    scores: th.Tensor | None  # (batch, n) priority scores S in the policy's score form
    roles: th.Tensor | None  # (batch, n, role_dim) role vectors g fed to RGCA
    role_probs: th.Tensor | None  # (batch, n, n_roles) noise-free softmax of the role logits


class EvalOutput(NamedTuple):
    """Training-time re-evaluation of stored rollout steps (with gradients)."""

    agent_values: th.Tensor  # (batch, n), normalised (what the value head predicts)
    agent_log_probs: th.Tensor  # (batch, n)
    agent_entropy: th.Tensor  # (batch, n)
    order_log_prob: th.Tensor  # (batch,)
    order_entropy: th.Tensor  # (batch,)
    order_max_entropy: th.Tensor  # (batch,) log m! for the m living agents: the entropy of uniform orders
    roles: RoleOutput | None
    scores: th.Tensor | None


class RPMATPolicy(ActorCriticPolicy):
    """RPMAT actor-critic over the joint multi-agent env.

    :param observation_space: the joint env's Dict space (``obs``, ``state``, ``alive``, ``action_mask``)
    :param action_space: ``Box(n_agents, act_dim)`` or ``MultiDiscrete([A] * n_agents)``
    :param lr_schedule: learning-rate schedule
    :param n_embd: transformer width
    :param n_head: attention heads
    :param n_block: blocks in the encoder and in the decoder
    :param order: ``"learned"`` (Plackett-Luce over scores), ``"fixed"`` (agent index order) or
        ``"random"`` (a uniformly random order each step)
    :param roles: role vectors fed to RGCA: ``"learned"`` (role encoder), ``"agent_id"`` (static
        one-hot ids, RPMAT-Fix), ``"random"`` (a random one-hot role each step, RPMAT-Random), or
        ``"none"`` (scores from ``o_hat`` only, PMAT)
    :param n_roles: number of role prototypes ``d``
    :param role_hidden: GRU / prototype size
    :param history_len: observations the role encoder sees (current one included); with
        ``role_memory="recurrent"``, the length of the chunks training runs the GRU over
        (truncated back-propagation through time)
    :param role_memory: ``"recurrent"`` (default): the role GRU's state is carried through the
        episode, one GRU step per env step when acting, and training runs the GRU once over each
        chunk of ``history_len`` consecutive steps from the state stored at its start;
        ``"window"``: the GRU reruns over the last ``history_len`` observations at every step (see
        :mod:`sb3_rpmat.role_memory`)
    :param tokens: what each decoder token says of the agent that took the previous action
        (:mod:`sb3_rpmat.nn.decoder`): ``"action"``: nothing (MAT's token: which actions came
        before, not whose); ``"agent"``: that agent's encoder features ``o_hat``; ``"agent_role"``
        (default): those and its role vector ``g`` (needs ``roles`` other than ``"none"``)
    :param order_lr_scale: the learning rate of what only makes the order (the scorer and the role
        encoder) as a multiple of the policy's; they get their own optimizer parameter group, so
        Adam's per-parameter scaling does not cancel ``rank_coef`` there
    :param gumbel_tau: Gumbel-Softmax temperature (Eq 5)
    :param score_scale: the Plackett-Luce logits' multiplier (an inverse temperature); 1 with
        ``score_form="paper"`` is the paper's Eq 10-11, 1 with ``"pmat"`` is PMAT's code
    :param score_form: how the scorer's output ``x`` makes the scores ``S`` and the logits
        (:mod:`sb3_rpmat.nn.rgca`): ``"paper"``: ``S = sigmoid(x)``, logits ``score_scale * S``;
        ``"pmat"``: ``S = 9 sigmoid(x) + 1``, order probabilities proportional to ``S ** score_scale``;
        ``"logit"``: ``S = x``, logits ``score_scale * x``
    :param log_std_init: initial log-std of Gaussian actions
    :param std_bound: ``None``: a free log-std; a number ``b``: std ``= b * sigmoid(p)``, in ``(0, b)``,
        as MAT (``b = 0.5``; MAT's start ``0.5 * sigmoid(1) = 0.37`` is ``log_std_init = -1``)
    :param use_sde: what SB3's algorithms pass; gSDE is not supported (must be ``False``)

    Keyword-only switches that the presets leave at their defaults, for ablations and
    evaluation (the role assignment's form, where the rank loss's gradient goes, the
    initialisation, what stays sampled under greedy actions):

    :param role_assign: the role vectors ``g`` fed to RGCA (:mod:`sb3_rpmat.nn.role_encoder`):
        ``"soft"``: Gumbel-Softmax samples (Eq 5) in training, the noise-free softmax when acting
        greedily; ``"hard"``: one-hot samples with the soft gradient (straight-through) in
        training, the one-hot ``argmax`` when acting greedily
    :param encoder_rank_grad: ``True``: the scores see the encoder's ``o_hat`` as it is, so the rank
        loss (Eq 13) also trains the shared encoder, the value head's and the decoder's input;
        ``False``: they see ``o_hat`` detached, so the rank loss trains only what makes the scores
        (RGCA or PMAT's scorer, and the role encoder), as Eq 13's ratio is written, over "the
        parameters of RGCA". The numbers acting and training compute are the same either way.
    :param rank_places: ``None`` (default): the order's log-probability, which the rank loss's
        ratio (Eq 13) compares, is the whole Plackett-Luce order's; a number ``k``: that of its first
        ``k`` places only (a top-k Plackett-Luce: who acts first, ..., k-th). The ratio then carries
        no factor of the later places, whose choices the team advantage says least about; they
        still get the order entropy's gradient. Acting samples the whole order either way.
    :param init: ``"mat"``: MAT's initialisation (orthogonal, gain 0.01 on output layers, ReLU gain
        where an activation follows, zero biases; :mod:`sb3_rpmat.nn.init`) for the modules MAT
        has, the encoder and the decoder, while RPMAT's own (role encoder, RGCA / PMAT scorer)
        keep PyTorch's defaults; ``"torch"``: PyTorch's defaults everywhere. PMAT's scorer always
        has PMAT's initialisation.
    :param sample_when_greedy: what stays sampled when acting greedily (``deterministic=True``), a
        subset of ``("order", "roles")``: the Plackett-Luce order, the Gumbel-Softmax (or hard)
        roles. Actions stay the greedy ones. ``()`` (default): everything greedy. Greedy orders and
        noise-free roles are inputs training may rarely see (``order/greedy_share``); keeping them
        sampled evaluates the policy on the inputs it was trained on. :meth:`set_sample_when_greedy`
        changes it on a loaded model; :meth:`set_greedy_when_sampled` is its converse for sampled actions.

    The class defaults are those of the ``rpmat`` preset (:mod:`sb3_rpmat.presets`, the default
    section of ``hyperparams/rpmat.yml``).
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        n_embd: int = 64,
        n_head: int = 1,
        n_block: int = 1,
        order: str = "learned",
        roles: str = "learned",
        n_roles: int = 4,
        role_hidden: int = 64,
        history_len: int = 8,
        role_memory: str = "recurrent",
        tokens: str = "agent_role",
        gumbel_tau: float = 1.0,
        score_scale: float = 1.0,
        score_form: str = "logit",
        order_lr_scale: float = 1.0,
        log_std_init: float = -1.0,
        std_bound: float | None = None,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        use_sde: bool = False,
        *,
        role_assign: str = "soft",
        encoder_rank_grad: bool = True,
        rank_places: int | None = None,
        init: str = "mat",
        sample_when_greedy: tuple[str, ...] | list[str] = (),
        **unknown: Any,
    ) -> None:
        if unknown:
            known = [name for name in inspect.signature(RPMATPolicy.__init__).parameters
                     if name not in ("self", "observation_space", "action_space", "lr_schedule", "unknown")]
            raise TypeError(f"RPMATPolicy got unknown keyword argument(s) {', '.join(sorted(unknown))}; "
                            f"known: {', '.join(known)}")
        if use_sde:
            raise ValueError("RPMATPolicy does not support gSDE; use use_sde=False")
        self.n_agents, self.obs_dim, self.act_dim, self.discrete = joint_space_dims(
            observation_space, action_space, type(self).__name__
        )
        if order not in ORDER_MODES:
            raise ValueError(f"order must be one of {ORDER_MODES}, got {order!r}")
        if roles not in ROLE_MODES:
            raise ValueError(f"roles must be one of {ROLE_MODES}, got {roles!r}")
        if order != "learned" and roles != "none":
            raise ValueError(f"roles={roles!r} only shape a learned order; use roles='none' with order={order!r}")
        if history_len < 1:
            raise ValueError(f"history_len must be >= 1, got {history_len}")
        memory_type(role_memory)  # raises for an unknown kind
        if score_form not in SCORE_FORMS:
            raise ValueError(f"score_form must be one of {SCORE_FORMS}, got {score_form!r}")
        if role_assign not in ROLE_ASSIGN:
            raise ValueError(f"role_assign must be one of {ROLE_ASSIGN}, got {role_assign!r}")
        if init not in ("mat", "torch"):
            raise ValueError(f"init must be 'mat' or 'torch', got {init!r}")
        if tokens not in TOKEN_MODES:
            raise ValueError(f"tokens must be one of {TOKEN_MODES}, got {tokens!r}")
        if tokens == "agent_role" and roles == "none":
            raise ValueError("tokens='agent_role' needs role vectors: use tokens='agent' with roles='none'")
        if order_lr_scale <= 0:
            raise ValueError(f"order_lr_scale must be > 0, got {order_lr_scale}")
        if rank_places is not None and (isinstance(rank_places, bool) or int(rank_places) != rank_places
                                        or rank_places < 1):
            raise ValueError(f"rank_places must be a whole number >= 1 or None, got {rank_places!r}")
        self.rank_places = None if rank_places is None else int(rank_places)
        self.tokens = tokens
        self.order_lr_scale = float(order_lr_scale)
        self.init = init
        self.std_bound = std_bound
        self.n_embd, self.n_head, self.n_block = n_embd, n_head, n_block
        self.order_mode, self.role_mode = order, roles
        self.n_roles, self.role_hidden, self.history_len = n_roles, role_hidden, history_len
        self.role_memory = role_memory
        self.gumbel_tau, self.score_scale = gumbel_tau, score_scale
        self.score_form, self.role_assign = score_form, role_assign
        self.encoder_rank_grad = bool(encoder_rank_grad)
        self.set_sample_when_greedy(sample_when_greedy)
        self.greedy_when_sampled: tuple[str, ...] = ()
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            ortho_init=False,
            log_std_init=log_std_init,
            optimizer_class=optimizer_class,
            optimizer_kwargs=adam_kwargs(optimizer_class, optimizer_kwargs),
        )

    # construction ------------------------------------------------------------------------------
    @property
    def learns_order(self) -> bool:
        return self.order_mode == "learned"

    @property
    def uses_history(self) -> bool:
        """The policy has a role encoder, so a role memory to carry (:meth:`advance_memory`)."""
        return self.role_mode == "learned"

    @property
    def memory_kind(self) -> str | None:
        """The role memory the rollout carries and the buffer stores (``None``: no role encoder)."""
        return self.role_memory if self.uses_history else None

    @property
    def role_noise_dim(self) -> int:
        """Size of the per-agent noise the buffer must store to replay the role sample."""
        return self.n_roles if self.role_mode in ("learned", "random") else 0

    def _build(self, lr_schedule: Schedule) -> None:
        self.encoder = MATEncoder(self.obs_dim, self.n_embd, self.n_head, self.n_block)
        self.value_norm = ValueNormalizer()
        self.role_encoder = None
        self.scorer: RGCA | ObservationScorer | None = None
        if self.role_mode == "learned":
            self.role_encoder = RoleEncoder(self.obs_dim, self.n_roles, self.role_hidden, self.gumbel_tau)
        if self.learns_order:
            role_dim = self.n_agents if self.role_mode == "agent_id" else self.n_roles
            self.scorer = ObservationScorer(self.n_embd) if self.role_mode == "none" else RGCA(role_dim, self.n_embd)
        self.decoder = OrderedDecoder(
            self.act_dim, self.discrete, self.n_embd, self.n_head, self.n_block, self.log_std_init, self.std_bound,
            who_dim=self.who_dim,
        )
        if self.init == "mat":  # MAT's modules as MAT: near-zero actions at the start
            mat_init_(self.encoder)
            mat_init_(self.decoder)
        self._make_optimizer(lr_schedule(1))

    @property
    def who_dim(self) -> int:
        """Size of the identity features a decoder token carries (``tokens``): 0, ``n_embd`` or more."""
        if self.tokens == "action":
            return 0
        if self.tokens == "agent":
            return self.n_embd
        return self.n_embd + (self.n_agents if self.role_mode == "agent_id" else self.n_roles)

    def _make_optimizer(self, lr: float) -> None:
        """The optimizer, with what only makes the order (scorer, role encoder) in its own parameter
        group at ``order_lr_scale`` times the learning rate (the group's ``lr_scale``; RPMAT's
        learning-rate updates apply it). At ``order_lr_scale=1`` one group holds every parameter:
        the same update, with one fused Adam step instead of two."""
        order_modules = [m for m in (self.scorer, self.role_encoder) if m is not None]
        order_ids = {id(p) for m in order_modules for p in m.parameters()} if self.order_lr_scale != 1.0 else set()
        main = [p for p in self.parameters() if id(p) not in order_ids]
        groups: list[dict[str, Any]] = [{"params": main, "lr_scale": 1.0}]
        if order_ids:
            order_params = [p for m in order_modules for p in m.parameters()]
            groups.append({"params": order_params, "lr": lr * self.order_lr_scale, "lr_scale": self.order_lr_scale})
        self.optimizer = self.optimizer_class(groups, lr=lr, **self.optimizer_kwargs)  # type: ignore[call-arg]

    def load_state_dict(self, state_dict: Any, strict: bool = True, assign: bool = False) -> Any:
        """Load weights; a policy saved with action-only decoder tokens refuses in one line."""
        saved_decoder = any(str(key).startswith("decoder.") for key in state_dict)
        if self.decoder.who_embed is not None and saved_decoder and "decoder.who_embed.weight" not in state_dict:
            raise ValueError(
                "this checkpoint's decoder has action-only tokens (saved before tokens carried the acting "
                "agent); load it with policy_kwargs tokens='action' "
                "(RPMAT.load(path, custom_objects={'policy_kwargs': {..., 'tokens': 'action'}})) or retrain"
            )
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        for key in ("net_arch", "activation_fn", "ortho_init", "use_sde", "full_std", "use_expln",
                    "squash_output", "features_extractor_class", "features_extractor_kwargs",
                    "share_features_extractor", "normalize_images"):
            data.pop(key, None)
        data.update(
            n_embd=self.n_embd, n_head=self.n_head, n_block=self.n_block, order=self.order_mode,
            roles=self.role_mode, n_roles=self.n_roles, role_hidden=self.role_hidden,
            history_len=self.history_len, role_memory=self.role_memory, tokens=self.tokens,
            gumbel_tau=self.gumbel_tau, score_scale=self.score_scale, score_form=self.score_form,
            role_assign=self.role_assign, encoder_rank_grad=self.encoder_rank_grad, rank_places=self.rank_places,
            order_lr_scale=self.order_lr_scale, sample_when_greedy=self.sample_when_greedy,
            init=self.init, std_bound=self.std_bound,
        )
        return data

    def set_sample_when_greedy(self, parts: tuple[str, ...] | list[str]) -> None:
        """What stays sampled when acting greedily: a subset of :data:`GREEDY_SAMPLED` (``()``: nothing)."""
        if isinstance(parts, str):
            parts = (parts,)
        unknown = sorted(set(parts) - set(GREEDY_SAMPLED))
        if unknown:
            raise ValueError(f"sample_when_greedy takes parts of {GREEDY_SAMPLED}, got {', '.join(map(repr, unknown))}")
        self.sample_when_greedy = tuple(part for part in GREEDY_SAMPLED if part in parts)

    def set_greedy_when_sampled(self, parts: tuple[str, ...] | list[str]) -> None:
        """What is picked greedily while the actions are sampled (``deterministic=False``), a subset of
        :data:`GREEDY_SAMPLED` (``()``, the default: everything sampled, as in training). An analysis
        knob, not saved with the model: ``("order",)`` plays sampled actions in the greedy order, to
        compare with the sampled order where greedy actions score nothing (``experiments/order_gap.py``)."""
        if isinstance(parts, str):
            parts = (parts,)
        unknown = sorted(set(parts) - set(GREEDY_SAMPLED))
        if unknown:
            raise ValueError(f"greedy_when_sampled takes parts of {GREEDY_SAMPLED}, "
                             f"got {', '.join(map(repr, unknown))}")
        self.greedy_when_sampled = tuple(part for part in GREEDY_SAMPLED if part in parts)

    # role memory (sb3_rpmat.role_memory) -----------------------------------------------------
    def advance_memory(
        self, memory: RoleMemory | None, obs: th.Tensor, episode_start: th.Tensor | None
    ) -> RoleMemory | None:
        """The role memory after the observation just received (the role GRU's step happens here).

        :param memory: what the last call returned, or ``None`` (nothing seen yet)
        :param obs: ``(batch, n, obs_dim)``
        :param episode_start: ``(batch,)`` bool, True where ``obs`` starts an episode
        :return: a :class:`~sb3_rpmat.role_memory.WindowMemory` or
            :class:`~sb3_rpmat.role_memory.RecurrentMemory`; ``None`` without a role encoder
        """
        if self.role_encoder is None:
            return None
        with th.no_grad(), native_kernels():
            if memory is None:
                memory = memory_type(self.role_memory).empty(obs, self.role_hidden, self.history_len)
            return memory.advance(self.role_encoder, obs, episode_start)

    # the model ---------------------------------------------------------------------------------
    def _role_vectors(
        self, obs: TensorDict, memory: RoleMemory | RoleBatch | None, role_noise: th.Tensor | None, sample: bool
    ) -> tuple[th.Tensor | None, RoleOutput | None, th.Tensor | None]:
        """Role vectors ``g`` for RGCA, the role encoder's output and the noise to store.

        The memory reads its own role logits: an acting memory from the GRU states it carries, a
        training input by rerunning the GRU (the same numbers); ``None``: the current observation only.
        """
        agent_obs = obs["obs"]
        if self.role_mode == "none":
            return None, None, None
        if self.role_mode == "agent_id":
            return agent_obs[..., -self.n_agents :], None, None  # the joint env's one-hot ids
        if self.role_mode == "random":
            if role_noise is None:  # a random one-hot role, greedy actions included: what training saw
                idx = th.randint(self.n_roles, agent_obs.shape[:2], device=agent_obs.device)
                role_noise = th.nn.functional.one_hot(idx, self.n_roles).float()
            return role_noise, None, role_noise
        assert self.role_encoder is not None
        if memory is None:
            length = th.ones(agent_obs.shape[0], dtype=th.long, device=agent_obs.device)
            role = self.role_encoder(agent_obs.unsqueeze(1), length)
        else:
            role = memory.read(self.role_encoder)
        if role_noise is None and sample:
            role_noise = sample_gumbel(role.logits)
        hard = self.role_assign == "hard"
        return self.role_encoder.assign(role.logits, role_noise, hard), role, role_noise

    def _order_distribution(self, scores: th.Tensor | None, alive: th.Tensor) -> PlackettLuce | None:
        """Plackett-Luce over the living agents (the dead after them), ``None`` for a fixed order."""
        if self.order_mode == "fixed":
            return None
        living = alive > 0.5
        if self.order_mode == "random":
            return PlackettLuce(alive.new_zeros(alive.shape), living)  # uniform over the living's orders
        assert scores is not None
        return PlackettLuce(self.order_logits(scores), living)  # Eq 11

    def order_logits(self, scores: th.Tensor) -> th.Tensor:
        """The Plackett-Luce logits of priority scores ``S`` ``(batch, n)`` (``score_form``, ``score_scale``)."""
        return order_logits(scores, self.score_form, self.score_scale)

    def _fixed_order(self, batch: int, device: th.device) -> th.Tensor:
        return th.arange(self.n_agents, device=device).expand(batch, -1)

    def _encode(
        self, obs: TensorDict, memory: RoleMemory | RoleBatch | None, role_noise: th.Tensor | None, sample: bool
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None, RoleOutput | None, th.Tensor | None, th.Tensor | None]:
        o_hat, values = self.encoder(obs["obs"])  # (batch, n, n_embd), (batch, n)
        g, role, role_noise = self._role_vectors(obs, memory, role_noise, sample)
        if self.scorer is None:
            return o_hat, values, g, role, role_noise, None
        raw = self.scorer(g, o_hat if self.encoder_rank_grad else o_hat.detach(), obs["alive"])  # (batch, n)
        scores = priority_scores(raw, self.score_form)
        return o_hat, values, g, role, role_noise, scores

    @th.no_grad()
    def act(self, obs: TensorDict, memory: RoleMemory | None = None, deterministic: bool = False) -> ActOutput:
        """Rollout step: sample (or pick greedily) roles, an order and the actions.

        :param obs: joint observation tensors
        :param memory: what :meth:`advance_memory` returned for ``obs`` (``None``: the role encoder
            sees the current observation only)
        :param deterministic: greedy order (MAT-Random keeps its random order), noise-free roles (RPMAT-Random keeps
            its random one-hot roles), mean / argmax actions: the ablations act greedily as they were trained;
            the parts named in ``sample_when_greedy`` stay sampled
        """
        with native_kernels():  # rollout-sized tensors: see sb3_rpmat.common.kernels
            return self._act(obs, memory, deterministic)

    def _act(self, obs: TensorDict, memory: RoleMemory | None, deterministic: bool) -> ActOutput:
        if deterministic:
            sample_roles = "roles" in self.sample_when_greedy
        else:
            sample_roles = "roles" not in self.greedy_when_sampled
        o_hat, values, g, role, role_noise, scores = self._encode(obs, memory, None, sample_roles)
        batch = o_hat.shape[0]
        dist = self._order_distribution(scores, obs["alive"])
        if dist is None:
            order = self._fixed_order(batch, o_hat.device)
            order_log_prob = o_hat.new_zeros(batch)
        else:  # MAT-Random's order stays random when actions are greedy: that is the ablation
            picked = "order" not in self.sample_when_greedy if deterministic else "order" in self.greedy_when_sampled
            greedy_order = picked and self.order_mode != "random"
            order = dist.get_order(greedy_order)
            order_log_prob = dist.log_prob(order, self.rank_places)
        ident = self._identities(o_hat, g)
        decoded = self.decoder.generate(o_hat, order, obs["action_mask"], deterministic, ident=ident,
                                       ident_has_enc=True)
        role_probs = None if role is None else th.softmax(role.logits, dim=-1)
        return ActOutput(
            decoded.actions, decoded.log_prob, self.value_norm.denormalize(values), order,
            order_log_prob, role_noise, scores, g, role_probs,
        )

    def _identities(self, o_hat: th.Tensor, g: th.Tensor | None) -> th.Tensor | None:
        """What each decoder token says of the agent that acted (``tokens``), agent-indexed."""
        if self.tokens == "action":
            return None
        if self.tokens == "agent":
            return o_hat
        assert g is not None  # "agent_role" needs roles (checked at construction)
        return th.cat([o_hat, g.to(o_hat.dtype)], dim=-1)

    def evaluate(
        self,
        obs: TensorDict,
        actions: th.Tensor,
        order: th.Tensor,
        memory: RoleBatch | RoleMemory | None,
        role_noise: th.Tensor | None = None,
        order_entropy_grad: bool = True,
    ) -> EvalOutput:
        """Re-score stored steps in their stored order, replaying the stored role noise.

        :param actions: ``(batch, n)`` or ``(batch, n, A)`` agent-indexed
        :param order: ``(batch, n)`` the sampled order
        :param memory: the minibatch's role memory (``RPMATRolloutSamples.role_memory``; an acting
            memory also works, without gradients into the GRU)
        :param role_noise: the stored Gumbel noise (or random roles)
        :param order_entropy_grad: ``False``: the order entropy is a diagnostic only, computed
            without a graph (RPMAT with ``order_ent_coef=0``; for n = 8 its backward was ~1 ms of a
            minibatch of 100)
        """
        o_hat, values, g, role, _, scores = self._encode(obs, memory, role_noise, sample=False)
        log_prob, entropy = self.decoder.evaluate(o_hat, order, actions, obs["action_mask"], self._identities(o_hat, g),
                                                 ident_has_enc=True)
        dist = self._order_distribution(scores, obs["alive"])
        if dist is None:
            order_log_prob = order_entropy = max_entropy = o_hat.new_zeros(o_hat.shape[0])
        else:
            order_log_prob = dist.log_prob(order, self.rank_places)
            with th.set_grad_enabled(th.is_grad_enabled() and order_entropy_grad):
                order_entropy = dist.entropy(order)
            max_entropy = dist.max_entropy()
        return EvalOutput(values, log_prob, entropy, order_log_prob, order_entropy, max_entropy, role, scores)

    @th.no_grad()
    def agent_values(self, obs: TensorDict) -> th.Tensor:
        """Denormalised per-agent values ``(batch, n)``; they depend on the current observation only."""
        with native_kernels():
            return self.value_norm.denormalize(self.encoder(obs["obs"])[1])

    # SB3 interface -----------------------------------------------------------------------------
    def _team(self, per_agent: th.Tensor, obs: TensorDict) -> th.Tensor:
        return alive_mean(per_agent, obs["alive"])

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """SB3's rollout call, without history: actions, team value ``(batch, 1)``, joint log-prob."""
        obs = cast(TensorDict, obs)
        out = self.act(obs, deterministic=deterministic)
        log_prob = (out.agent_log_probs * obs["alive"]).sum(-1) + out.order_log_prob
        return self._flat(out.actions), self._team(out.agent_values, obs).unsqueeze(-1), log_prob

    def _flat(self, actions: th.Tensor) -> th.Tensor:
        return actions if self.discrete else actions.reshape(actions.shape[0], -1)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._flat(self.act(cast(TensorDict, observation), deterministic=deterministic).actions)

    def predict_values(self, obs: PyTorchObs) -> th.Tensor:
        obs = cast(TensorDict, obs)
        return self._team(self.agent_values(obs), obs).unsqueeze(-1)

    def evaluate_actions(self, obs: PyTorchObs, actions: th.Tensor):  # type: ignore[override]
        raise NotImplementedError(
            "RPMATPolicy is trained by sb3_rpmat.RPMAT, which stores the sampled agent order: "
            "load the checkpoint with RPMAT.load(path) to continue training (PPO.load is for acting)."
        )

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Act from numpy observations, keeping the role encoder's history in ``state``.

        Like SB3's recurrent policies: pass the returned ``state`` and ``episode_start`` back on
        the next call (``evaluate_policy`` and ``EvalCallback`` do). ``state`` is
        the role memory's fields as numpy arrays when the policy has a role encoder, else ``None``.
        """
        self.set_training_mode(False)
        obs_any, vectorized = self.obs_to_tensor(observation)
        obs = cast(TensorDict, obs_any)
        memory = None
        if self.uses_history:
            kind = memory_type(self.role_memory)
            prev = None if state is None else kind(*(th.as_tensor(field, device=self.device) for field in state))
            starts = None if episode_start is None else th.as_tensor(np.asarray(episode_start), device=self.device)
            memory = self.advance_memory(prev, obs["obs"], starts)
        actions = env_actions(self.act(obs, memory, deterministic=deterministic).actions.cpu().numpy(),
                              self.action_space)
        if not vectorized:
            actions = actions.squeeze(axis=0)
        new_state = None if memory is None else tuple(field.cpu().numpy() for field in memory)
        return actions, new_state
