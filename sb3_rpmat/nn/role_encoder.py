"""The role encoder (Eq 5-7): trajectory GRU, role prototypes and Gumbel-Softmax assignment.

Each agent's recent observation history is summarised by a GRU into ``Z_traj``; ``d`` learnable
role prototypes ``Z_Phi`` come out of an MLP; the role logits are ``L = Z_traj . Z_Phi^T`` and the
role assignment vector is ``g = GumbelSoftmax(L, tau)`` (Eq 5).

History: :meth:`RoleEncoder.forward` takes a right-aligned window of the last ``H`` observations
(the newest last) and how many of them belong to the current episode (``length``). The window is
rotated so that the episode's part starts at position 0 and the GRU runs from a zero state: its
output at ``length - 1`` depends on nothing before the episode started, which is what restarts
the history at episode boundaries. What the policy carries between env steps, what the rollout
buffer stores and how training rebuilds it is :mod:`sb3_rpmat.role_memory`: the window memory
carries one GRU run per window position (:meth:`RoleEncoder.step_runs` advances them all by one
step per env step); the recurrent memory carries one state through the episode
(:meth:`RoleEncoder.step`) and trains on chunks of consecutive steps
(:meth:`RoleEncoder.run_chunks`). All three share one GRU cell (:meth:`RoleEncoder.cell`, the
formula of ``nn.GRU``), so acting and training compute the same numbers.

Regularisers: ``L_distinct`` (Eq 6) keeps prototypes apart. The prototypes are L2-normalised,
and on unit vectors the paper's mean pairwise squared distance is a function of their centroid
only (``2 d^2 - 2 ||sum_j z_j||^2``): duplicated prototypes ``{a, a, -a, -a}`` score as well as a
regular simplex. :data:`DISTINCT_FORMS` selects ``"paper"``, Eq 6 as written (``RPMAT``'s
default), or ``"uniformity"``, ``log mean_{j != l} exp(-t ||z_j - z_l||^2)``, which any two
coinciding prototypes raise. ``L_balance`` (:meth:`RoleEncoder.balance_loss`) is
``KL(batch-mean role distribution || uniform)`` over alive agent-steps, as mixture-of-experts
load balancing: it is zero only when the roles are used equally. ``L_consist`` (Eq 7) is
``KL(P_{t-1} || P_t)`` between the role distributions of a step and the step before it (the
window memory: the last two positions of the window), over alive agents of samples whose
episode has at least two steps in the memory.

Role assignment (:data:`ROLE_ASSIGN`): ``"soft"`` feeds RGCA the Gumbel-Softmax vector (Eq 5)
when sampling and ``softmax(L / tau)`` when acting greedily; ``"hard"`` feeds the one-hot
``argmax(L + Gumbel)`` with the soft vector's gradient (straight-through Gumbel-Softmax) when
sampling and the one-hot ``argmax(L)`` when acting greedily: a value training also feeds it.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from typing import NamedTuple, cast

import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_rpmat.nn.encoder import mlp

DISTINCT_FORMS = ("paper", "uniformity")
ROLE_ASSIGN = ("soft", "hard")
#: the uniformity loss's ``t`` (unit vectors: squared distances in [0, 4])
UNIFORMITY_T = 2.0


class RoleOutput(NamedTuple):
    logits: th.Tensor  # (batch, n_agents, n_roles) role logits L at time t
    prev_logits: th.Tensor  # (batch, n_agents, n_roles) at t-1 (meaningful where length >= 2)
    length: th.Tensor  # (batch,) steps of the current episode inside the window


def left_align(history: th.Tensor, length: th.Tensor) -> th.Tensor:
    """Rotate right-aligned windows so that each episode's steps start at position 0.

    :param history: ``(batch, H, ...)`` newest observation last
    :param length: ``(batch,)`` in ``[1, H]``
    :return: ``(batch, H, ...)`` with the last ``length`` steps moved to the front
    """
    batch, horizon = history.shape[:2]
    positions = th.arange(horizon, device=history.device)
    index = (positions.unsqueeze(0) + (horizon - length).unsqueeze(1)) % horizon  # (batch, H)
    index = index.view(batch, horizon, *([1] * (history.dim() - 2))).expand_as(history)
    return history.gather(1, index)


class RoleEncoder(nn.Module):
    """Trajectory encoder and role prototypes.

    :param obs_dim: per-agent observation size
    :param n_roles: number of role prototypes ``d``
    :param hidden: GRU and prototype size
    :param tau: Gumbel-Softmax temperature
    """

    def __init__(self, obs_dim: int, n_roles: int = 4, hidden: int = 64, tau: float = 1.0) -> None:
        super().__init__()
        if n_roles < 2:
            raise ValueError(f"n_roles must be at least 2 (the distinct-role loss compares pairs), got {n_roles}")
        if tau <= 0:
            raise ValueError(f"gumbel temperature tau must be positive, got {tau}")
        self.n_roles = n_roles
        self.tau = tau
        self.input = nn.Sequential(nn.LayerNorm(obs_dim), nn.Linear(obs_dim, hidden), nn.GELU())
        self.gru = nn.GRU(hidden, hidden, batch_first=True)
        self.prototype_seed = nn.Parameter(th.randn(n_roles, hidden))
        self.prototype_mlp = mlp(hidden, hidden, hidden)
        #: (d, d) 1e4 on the diagonal: drops the pairs j == l from the uniformity loss (not saved)
        self.diagonal_mask: th.Tensor
        self.register_buffer("diagonal_mask", th.eye(n_roles) * 1e4, persistent=False)
        self._shared: list[th.Tensor | None] | None = None  # set by shared_prototypes()

    def prototypes(self) -> th.Tensor:
        """Role prototypes ``Z_Phi``, unit length: ``(n_roles, hidden)``.

        Inside :meth:`shared_prototypes`, computed once and reused.
        """
        if self._shared is not None and self._shared[0] is not None:
            return self._shared[0]
        protos = F.normalize(self.prototype_mlp(self.prototype_seed), dim=-1)
        if self._shared is not None:
            self._shared[0] = protos
        return protos

    @contextmanager
    def shared_prototypes(self) -> Iterator[None]:
        """Within the block every :meth:`prototypes` call returns one tensor (one graph for a loss
        that reads the prototypes several times: the role logits and ``L_distinct``); the weights
        must not change inside it."""
        self._shared = [None]
        try:
            yield
        finally:
            self._shared = None

    def forward(self, history: th.Tensor, length: th.Tensor) -> RoleOutput:
        """:param history: ``(batch, H, n_agents, obs_dim)`` right-aligned, newest last.

        :param length: ``(batch,)`` long, steps of the current episode in the window (1..H)
        """
        batch, horizon, n_agents, obs_dim = history.shape
        length = length.clamp(1, horizon)
        x = left_align(history, length)  # (batch, H, n_agents, obs_dim)
        x = x.permute(0, 2, 1, 3).reshape(batch * n_agents, horizon, obs_dim)
        out, _ = self.gru(self.input(x))  # (batch * n_agents, H, hidden); causal, from zero
        last = length.repeat_interleave(n_agents) - 1  # (batch * n_agents,)
        rows = th.arange(batch * n_agents, device=history.device)
        z_now = out[rows, last]
        z_prev = out[rows, (last - 1).clamp_min(0)]
        protos = self.prototypes()
        logits = (z_now @ protos.T).view(batch, n_agents, self.n_roles)  # L = Z_traj . Z_Phi^T
        prev_logits = (z_prev @ protos.T).view(batch, n_agents, self.n_roles)
        return RoleOutput(logits, prev_logits, length)

    def input_gates(self, obs: th.Tensor) -> th.Tensor:
        """The GRU's input projection ``W_i x + b_i`` of observations ``(..., obs_dim)`` -> ``(..., 3 hidden)``."""
        return F.linear(self.input(obs), cast(th.Tensor, self.gru.weight_ih_l0), cast(th.Tensor, self.gru.bias_ih_l0))

    def cell(self, gates_in: th.Tensor, h: th.Tensor) -> th.Tensor:
        """One GRU step from ``h`` ``(..., hidden)`` given the input projection ``(..., 3 hidden)``.

        ``nn.GRU``'s formula: ``r, z = sigmoid(W_i x + b_i + W_h h + b_h)``,
        ``n = tanh(W_in x + b_in + r (W_hn h + b_hn))``, ``h' = n + z (h - n)``.
        """
        gates_h = F.linear(h, cast(th.Tensor, self.gru.weight_hh_l0), cast(th.Tensor, self.gru.bias_hh_l0))
        cut = 2 * h.shape[-1]
        if gates_h.requires_grad:  # split: one backward node, where slices would each zero a full-size gradient
            in_rz, in_n = gates_in.split([cut, cut // 2], dim=-1)
            h_rz, h_n = gates_h.split([cut, cut // 2], dim=-1)
        else:  # acting: the same views, sliced (cheaper without autograd)
            in_rz, in_n, h_rz, h_n = gates_in[..., :cut], gates_in[..., cut:], gates_h[..., :cut], gates_h[..., cut:]
        r, z = th.sigmoid(in_rz + h_rz).chunk(2, dim=-1)
        candidate = th.tanh(th.addcmul(in_n, r, h_n))
        return th.addcmul(candidate, z, h - candidate)

    def step(self, obs: th.Tensor, h_prev: th.Tensor) -> th.Tensor:
        """One GRU step per agent (recurrent memory): ``(batch, n, obs_dim)``, ``(batch, n, hidden)`` -> ``h_t``."""
        return self.cell(self.input_gates(obs), h_prev)

    def step_runs(self, obs: th.Tensor, runs: th.Tensor) -> th.Tensor:
        """One GRU step of several runs on the same observation (the window memory when acting).

        :param obs: ``(batch, n, obs_dim)``; :param runs: ``(batch, R, n, hidden)`` GRU states
        :return: ``(batch, R, n, hidden)`` the states after ``obs`` (input projection computed once)
        """
        return self.cell(self.input_gates(obs).unsqueeze(1), runs)

    def run_chunks(self, obs: th.Tensor, h0: th.Tensor, reset: th.Tensor) -> th.Tensor:
        """The GRU once over each chunk of consecutive steps (recurrent memory, training).

        :param obs: ``(C, L, n, obs_dim)`` chunks of observations
        :param h0: ``(C, n, hidden)`` the state before each chunk's first step
        :param reset: ``(C, L)`` bool: the state is zeroed before these steps (an episode starts)
        :return: ``(C, L, n, hidden)`` the state after each step
        """
        gates_in = self.input_gates(obs)  # (C, L, n, 3 hidden): one projection for all steps
        keep = (~reset).to(gates_in.dtype)[..., None, None]  # (C, L, 1, 1)
        any_reset = reset.any(0).tolist()  # steps where some chunk resets: only those are masked
        h, states = h0, []
        for k, gates_k in enumerate(gates_in.unbind(1)):  # unbound, not sliced: one backward node
            h = self.cell(gates_k, h * keep[:, k] if any_reset[k] else h)
            states.append(h)
        return th.stack(states, dim=1)

    def logits(self, states: th.Tensor) -> th.Tensor:
        """Role logits ``L = Z_traj . Z_Phi^T`` of GRU states ``(..., hidden)`` -> ``(..., n_roles)``."""
        return states @ self.prototypes().T

    def from_states(self, h_now: th.Tensor, h_prev: th.Tensor, length: th.Tensor) -> RoleOutput:
        """Role logits from carried GRU states, no GRU step.

        :param h_now: ``(batch, n, hidden)`` the state after the current observation
        :param h_prev: ``(batch, n, hidden)`` the state before it (zeros at the episode's first step)
        :param length: ``(batch,)`` episode steps so far, counting this one (>= 2: ``h_prev`` is real)
        """
        protos = self.prototypes()
        return RoleOutput(h_now @ protos.T, h_prev @ protos.T, length)  # L = Z_traj . Z_Phi^T

    def assign(self, logits: th.Tensor, gumbel_noise: th.Tensor | None, hard: bool = False) -> th.Tensor:
        """Role assignment vector ``g`` (Eq 5). ``gumbel_noise=None`` gives the noise-free assignment.

        :param hard: one-hot ``argmax(logits + noise)`` with the soft vector's gradient (straight-through)
        """
        if gumbel_noise is not None:
            logits = logits + gumbel_noise
        soft = th.softmax(logits / self.tau, dim=-1)
        if not hard:
            return soft
        one_hot = F.one_hot(logits.argmax(-1), self.n_roles).to(soft.dtype)
        if not soft.requires_grad:
            return one_hot
        return one_hot + (soft - soft.detach())  # forward: the one-hot; backward: the soft vector's gradient

    def distinct_loss(self, form: str = "paper") -> th.Tensor:
        """``L_distinct`` over the unit prototypes (module docstring).

        ``"paper"``: Eq 6, minus the mean pairwise squared distance; for unit vectors
        ``sum_{j != l} ||z_j - z_l||^2 = 2 d^2 - 2 ||sum_j z_j||^2``. ``"uniformity"``:
        ``log mean_{j != l} exp(-t ||z_j - z_l||^2)`` with ``||z_j - z_l||^2 = 2 - 2 z_j . z_l``.
        """
        protos = self.prototypes()  # (d, hidden), unit rows
        d = self.n_roles
        if form == "paper":
            return -(2 * d * d - 2 * protos.sum(0).pow(2).sum()) / (d * (d - 1))
        if form != "uniformity":
            raise ValueError(f"distinct form must be one of {DISTINCT_FORMS}, got {form!r}")
        # -t ||z_j - z_l||^2 = 2t (z_j . z_l - 1); the diagonal pushed to -inf drops j == l
        gram = protos @ protos.T  # (d, d)
        exponent = (gram - self.diagonal_mask).mul(2 * UNIFORMITY_T)
        return exponent.logsumexp((0, 1)) - (2 * UNIFORMITY_T + math.log(d * (d - 1)))

    @staticmethod
    def balance_loss(logits: th.Tensor, alive: th.Tensor | None = None) -> th.Tensor:
        """``KL(p_bar || uniform)``: ``p_bar`` the mean role distribution ``softmax(L)`` over alive agent-steps.

        :param logits: ``(batch, n, d)`` role logits
        :param alive: ``(batch, n)`` 1 for alive agents (``None``: all)
        """
        return _balance(th.log_softmax(logits, dim=-1), alive)

    @staticmethod
    def consistency_loss(role: RoleOutput, alive: th.Tensor | None = None) -> th.Tensor:
        """Eq 7: ``KL(P_{t-1} || P_t)`` averaged over alive agents of the samples with a previous step.

        :param alive: ``(batch, n)`` 1 for alive agents (``None``: all)
        """
        return RoleEncoder.usage_losses(role, alive, balance=False)[0]

    @staticmethod
    def usage_losses(role: RoleOutput, alive: th.Tensor | None, balance: bool) -> tuple[th.Tensor, th.Tensor | None]:
        """Eq 7's ``L_consist`` and (with ``balance``) ``L_balance`` from one log-softmax of the role logits.

        :return: ``(consist, balance or None)``, see :meth:`consistency_loss` and :meth:`balance_loss`
        """
        valid = (role.length >= 2).to(role.logits.dtype).unsqueeze(-1)  # (batch, 1)
        weight = valid.expand(role.logits.shape[:2]) if alive is None else alive * valid  # (batch, n)
        log_p_now = th.log_softmax(role.logits, dim=-1)  # (batch, n, d)
        log_p_prev = th.log_softmax(role.prev_logits, dim=-1)
        kl = (log_p_prev.exp() * (log_p_prev - log_p_now)).sum(-1)  # (batch, n)
        consist = (kl * weight).sum() / weight.sum().clamp_min(1.0)
        return consist, _balance(log_p_now, alive) if balance else None


def _balance(log_p: th.Tensor, alive: th.Tensor | None) -> th.Tensor:
    """``KL(mean_alive softmax || uniform)`` from log-probabilities ``(batch, n, d)``."""
    probs = log_p.exp()
    if alive is None:
        mean = probs.mean((0, 1))  # (d,)
    else:
        mean = (probs * alive.unsqueeze(-1)).sum((0, 1)) / alive.sum().clamp_min(1.0)
    return (mean * mean.log()).sum() + math.log(mean.shape[-1])


def role_information(logits: th.Tensor, alive: th.Tensor | None = None) -> th.Tensor:
    """Mutual information between the role and the agent-step, ``H(E p) - E H(p)`` in nats.

    ``p = softmax(logits)`` is each agent-step's noise-free role distribution, the expectation is
    over alive agent-steps. It is 0 when every agent-step has the same distribution (constant
    logits: roles that only the Gumbel noise tells apart) and ``log d`` when each agent-step holds
    one role with certainty and the roles are used equally.

    :param logits: ``(batch, n, d)`` role logits
    :param alive: ``(batch, n)`` 1 for alive agents (``None``: all)
    """
    log_p = th.log_softmax(logits, dim=-1)
    probs = log_p.exp()
    weight = th.ones(logits.shape[:2], dtype=logits.dtype, device=logits.device) if alive is None else alive
    total = weight.sum().clamp_min(1.0)
    mean = (probs * weight.unsqueeze(-1)).sum((0, 1)) / total  # (d,)
    marginal = -(mean * mean.clamp_min(1e-12).log()).sum()
    conditional = (-(probs * log_p).sum(-1) * weight).sum() / total
    return marginal - conditional
