"""The role encoder (Eq 5-7): trajectory GRU, role prototypes and Gumbel-Softmax assignment.

Each agent's recent observation history is summarised by a GRU into ``Z_traj``; ``d`` learnable
role prototypes ``Z_Phi`` come out of an MLP; the role logits are ``L = Z_traj . Z_Phi^T`` and the
role assignment vector is ``g = GumbelSoftmax(L, tau)`` (Eq 5).

History: the policy is given a right-aligned window of the last ``H`` observations (the newest
last) and how many of them belong to the current episode (``length``). The window is rotated so
that the episode's part starts at position 0 and the GRU runs from a zero state: its output at
``length - 1`` depends on nothing before the episode started, which is what restarts the history
at episode boundaries. The same window can be rebuilt exactly from the rollout buffer, so
training sees the role logits the rollout saw. When acting, the policy does not rerun the GRU
over the window: it carries, for each window position, the run that started there
(:meth:`RoleEncoder.step_runs` advances them all by one step per env step) and reads the run
whose length is the window's, the same number.

Recurrent memory (``RPMATPolicy(role_memory="recurrent")``, an option; the window is the
default): the GRU's state is carried through the whole episode (reset at episode starts) and
advanced by one GRU step per env step (:meth:`RoleEncoder.step`), so acting costs one step
instead of ``H`` and the memory reaches back to the episode's start. Training reruns the GRU
over the last ``H`` steps (fewer at the episode's or the rollout's start) from the state stored
before them (``h0`` of :meth:`RoleEncoder.forward`): truncated back-propagation through time
over ``H`` steps, with exactly the rollout's numbers. Inside an episode shorter than ``H`` both
memories compute the same thing.

Regularisers: ``L_distinct`` (Eq 6) pushes prototypes apart. The paper's negative squared
distance is unbounded below, so here the prototypes are L2-normalised (distances lie in [0, 4]).
``L_consist`` (Eq 7) is ``KL(P_{t-1} || P_t)`` between the role distributions at the last two
positions of the window, for samples whose episode has at least two steps in it.
"""

from __future__ import annotations

from typing import NamedTuple, cast

import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_rpmat.nn.encoder import mlp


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

    def prototypes(self) -> th.Tensor:
        """Role prototypes ``Z_Phi``, unit length: ``(n_roles, hidden)``."""
        return F.normalize(self.prototype_mlp(self.prototype_seed), dim=-1)

    def forward(self, history: th.Tensor, length: th.Tensor, h0: th.Tensor | None = None) -> RoleOutput:
        """:param history: ``(batch, H, n_agents, obs_dim)`` right-aligned, newest last.

        :param length: ``(batch,)`` long, steps of the current episode in the window (1..H)
        :param h0: ``(batch, n_agents, hidden)`` GRU state before the window's first step of the
            episode (recurrent memory), or ``None`` for a zero start
        """
        batch, horizon, n_agents, obs_dim = history.shape
        length = length.clamp(1, horizon)
        x = left_align(history, length)  # (batch, H, n_agents, obs_dim)
        x = x.permute(0, 2, 1, 3).reshape(batch * n_agents, horizon, obs_dim)
        start = None if h0 is None else h0.reshape(1, batch * n_agents, -1).contiguous()
        out, _ = self.gru(self.input(x), start)  # (batch * n_agents, H, hidden); causal
        last = length.repeat_interleave(n_agents) - 1  # (batch * n_agents,)
        rows = th.arange(batch * n_agents, device=history.device)
        z_now = out[rows, last]
        z_prev = out[rows, (last - 1).clamp_min(0)]
        protos = self.prototypes()
        logits = (z_now @ protos.T).view(batch, n_agents, self.n_roles)  # L = Z_traj . Z_Phi^T
        prev_logits = (z_prev @ protos.T).view(batch, n_agents, self.n_roles)
        return RoleOutput(logits, prev_logits, length)

    def step(self, obs: th.Tensor, h_prev: th.Tensor) -> th.Tensor:
        """One GRU step per agent (recurrent memory): ``(batch, n, obs_dim)``, ``(batch, n, hidden)`` -> ``h_t``."""
        batch, n_agents, _ = obs.shape
        x = self.input(obs).reshape(batch * n_agents, 1, -1)
        out, _ = self.gru(x, h_prev.reshape(1, batch * n_agents, -1).contiguous())
        return out.view(batch, n_agents, -1)

    def step_runs(self, obs: th.Tensor, runs: th.Tensor) -> th.Tensor:
        """One GRU step of several runs on the same observation (the window memory when acting).

        :param obs: ``(batch, n, obs_dim)``; :param runs: ``(batch, R, n, hidden)`` GRU states
        :return: ``(batch, R, n, hidden)`` the states after ``obs``
        """
        gru, hidden = self.gru, runs.shape[-1]
        # nn.GRU's formula, with the input projection computed once for all runs:
        # r, z = sigmoid(W_i x + b_i + W_h h + b_h), n = tanh(W_in x + b_in + r (W_hn h + b_hn)), h' = n + z (h - n)
        w_ih, b_ih, w_hh, b_hh = (cast(th.Tensor, getattr(gru, name)) for name in
                                  ("weight_ih_l0", "bias_ih_l0", "weight_hh_l0", "bias_hh_l0"))
        gi = F.linear(self.input(obs), w_ih, b_ih).unsqueeze(1)  # (batch, 1, n, 3 hidden)
        gh = F.linear(runs, w_hh, b_hh)  # (batch, R, n, 3 hidden)
        r, z = th.sigmoid(gi[..., : 2 * hidden] + gh[..., : 2 * hidden]).chunk(2, dim=-1)
        candidate = th.tanh(th.addcmul(gi[..., 2 * hidden :], r, gh[..., 2 * hidden :]))
        return th.addcmul(candidate, z, runs - candidate)

    def from_states(self, h_now: th.Tensor, h_prev: th.Tensor, length: th.Tensor) -> RoleOutput:
        """Role logits from carried GRU states (recurrent memory), no GRU step.

        :param h_now: ``(batch, n, hidden)`` the state after the current observation
        :param h_prev: ``(batch, n, hidden)`` the state before it (zeros at the episode's first step)
        :param length: ``(batch,)`` episode steps so far, counting this one (>= 2: ``h_prev`` is real)
        """
        protos = self.prototypes()
        return RoleOutput(h_now @ protos.T, h_prev @ protos.T, length)  # L = Z_traj . Z_Phi^T

    def assign(self, logits: th.Tensor, gumbel_noise: th.Tensor | None) -> th.Tensor:
        """Role assignment vector ``g`` (Eq 5). ``gumbel_noise=None`` gives the noise-free softmax."""
        if gumbel_noise is not None:
            logits = logits + gumbel_noise
        return th.softmax(logits / self.tau, dim=-1)

    def distinct_loss(self) -> th.Tensor:
        """Eq 6: minus the mean pairwise squared distance between (unit) prototypes."""
        protos = self.prototypes()
        sq_dist = th.cdist(protos, protos).pow(2)
        d = self.n_roles
        return -sq_dist.sum() / (d * (d - 1))

    @staticmethod
    def consistency_loss(role: RoleOutput) -> th.Tensor:
        """Eq 7: ``KL(P_{t-1} || P_t)`` averaged over agents and samples with a previous step."""
        valid = (role.length >= 2).float()  # (batch,)
        log_p_now = th.log_softmax(role.logits, dim=-1)
        log_p_prev = th.log_softmax(role.prev_logits, dim=-1)
        kl = (log_p_prev.exp() * (log_p_prev - log_p_now)).sum(-1).mean(-1)  # (batch,)
        return (kl * valid).sum() / valid.sum().clamp_min(1.0)
