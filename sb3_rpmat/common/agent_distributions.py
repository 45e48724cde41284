"""Per-agent action distributions with masks.

Both the RPMAT decoder and the MAPPO baseline produce, for each agent, either logits over a
discrete action set (with an availability mask) or the mean of a diagonal Gaussian (with a mask
of the agent's real action dimensions). The classes here turn those into log-probabilities and
entropies *per agent*, keeping masked actions and padded dimensions out of both.

Every method works on arbitrary leading dimensions: ``(..., A)`` parameters give ``(...)``
log-probs, so the same code serves one decoder position ``(batch, A)`` and all agents at once
``(batch, n_agents, A)``.
"""

from __future__ import annotations

import math

import torch as th
from torch import nn

# A large negative logit for unavailable actions; finite so that a row with every action masked
# (which the env layer never produces) stays NaN-free.
MASKED_LOGIT = -1e8
_LOG_2PI = math.log(2.0 * math.pi)


def sample_gumbel(like: th.Tensor) -> th.Tensor:
    """Standard Gumbel noise shaped like ``like`` (used for exact categorical and PL samples)."""
    uniform = th.rand_like(like).clamp_(min=1e-12, max=1.0 - 1e-7)
    return -th.log(-th.log(uniform))


class MaskedCategorical:
    """Categorical over the available actions of each agent.

    :param logits: unnormalised scores ``(..., A)``
    :param mask: availability ``(..., A)``: nonzero where the action may be taken, or ``None``
    """

    def __init__(self, logits: th.Tensor, mask: th.Tensor | None = None) -> None:
        if mask is not None:
            logits = th.where(mask > 0.5, logits, th.full_like(logits, MASKED_LOGIT))
        self.logits = logits - th.logsumexp(logits, dim=-1, keepdim=True)
        self.mask = mask

    def log_prob(self, actions: th.Tensor) -> th.Tensor:
        """:param actions: ``(...)`` integer actions. :return: ``(...)`` log-probabilities."""
        return self.logits.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)

    def entropy(self) -> th.Tensor:
        probs = self.logits.exp()
        # Masked entries have p = 0 exactly (exp(-1e8)); 0 * finite logit = 0.
        return -(probs * self.logits).sum(-1)

    def sample(self) -> th.Tensor:
        return (self.logits + sample_gumbel(self.logits)).argmax(-1)

    def mode(self) -> th.Tensor:
        return self.logits.argmax(-1)

    def get_actions(self, deterministic: bool = False) -> th.Tensor:
        return self.mode() if deterministic else self.sample()


class MaskedDiagGaussian:
    """Diagonal Gaussian over each agent's real action dimensions (no squashing).

    :param mean: ``(..., A)``
    :param log_std: broadcastable to ``mean`` (a learned parameter shared by agents)
    :param dim_mask: ``(..., A)``, nonzero for the agent's real dimensions, or ``None``
    """

    def __init__(self, mean: th.Tensor, log_std: th.Tensor, dim_mask: th.Tensor | None = None) -> None:
        self.mean = mean
        self.log_std = log_std.expand_as(mean)
        self.mask = dim_mask

    def _masked_sum(self, per_dim: th.Tensor) -> th.Tensor:
        if self.mask is not None:
            per_dim = per_dim * self.mask
        return per_dim.sum(-1)

    def log_prob(self, actions: th.Tensor) -> th.Tensor:
        """:param actions: ``(..., A)``. :return: ``(...)`` log-densities over real dimensions."""
        z = (actions - self.mean) * th.exp(-self.log_std)
        return self._masked_sum(-0.5 * z.pow(2) - self.log_std - 0.5 * _LOG_2PI)

    def entropy(self) -> th.Tensor:
        return self._masked_sum(0.5 + 0.5 * _LOG_2PI + self.log_std)

    def sample(self) -> th.Tensor:
        action = self.mean + th.randn_like(self.mean) * self.log_std.exp()
        if self.mask is not None:
            action = action * self.mask
        return action

    def mode(self) -> th.Tensor:
        return self.mean if self.mask is None else self.mean * self.mask

    def get_actions(self, deterministic: bool = False) -> th.Tensor:
        return self.mode() if deterministic else self.sample()


AgentDistribution = MaskedCategorical | MaskedDiagGaussian


class AgentActionHead(nn.Module):
    """Maps per-agent features to a per-agent action distribution.

    :param in_dim: feature size
    :param action_dim: number of discrete actions, or the (padded) continuous action size
    :param discrete: categorical (True) or diagonal Gaussian (False)
    :param log_std_init: initial log standard deviation of the Gaussian
    """

    def __init__(self, in_dim: int, action_dim: int, discrete: bool, log_std_init: float = -1.0) -> None:
        super().__init__()
        self.discrete = discrete
        self.action_dim = action_dim
        self.net = nn.Linear(in_dim, action_dim)
        if not discrete:
            self.log_std = nn.Parameter(th.full((action_dim,), float(log_std_init)))

    def forward(self, features: th.Tensor, mask: th.Tensor | None) -> AgentDistribution:
        """:param features: ``(..., in_dim)``; :param mask: ``(..., action_dim)`` or ``None``."""
        out = self.net(features)
        if self.discrete:
            return MaskedCategorical(out, mask)
        return MaskedDiagGaussian(out, self.log_std, mask)


def actions_to_agents(actions: th.Tensor, n_agents: int, discrete: bool) -> th.Tensor:
    """Reshape SB3's flat joint actions to per-agent ones.

    :param actions: ``(batch, n_agents)`` (MultiDiscrete) or ``(batch, n_agents * A)`` / ``(batch, n_agents, A)``
    :return: ``(batch, n_agents)`` long, or ``(batch, n_agents, A)`` float
    """
    if discrete:
        return actions.reshape(actions.shape[0], n_agents).long()
    return actions.reshape(actions.shape[0], n_agents, -1).float()
