"""Decision-priority scorers: Role-Guided Cross-Attention (Eq 8-10) and PMAT's observation-only scorer.

RGCA queries the observation representations with the agents' role vectors::

    Q = G W_Q,  K = O_hat W_K,  V = O_hat W_V               (Eq 8)
    Att = softmax(Q K^T / sqrt(d_k)) V                       (Eq 9)
    S = sigmoid(MLP(Att + O_hat))                            (Eq 10)

so agent i's priority depends on what its role finds salient in the whole team's observations.

Both scorers return the raw priority ``x`` (the MLP's output, before Eq 10's sigmoid); the
*score form* (:data:`SCORE_FORMS`; :func:`priority_scores`, :func:`order_logits`) turns it into the scores ``S`` and the
Plackett-Luce logits (Eq 11):

* ``"paper"``: ``S = sigmoid(x)`` (Eq 10), logits ``= scale * S`` (Eq 11 with ``scale = 1``);
* ``"pmat"``: ``S = 9 sigmoid(x) + 1`` in ``[1, 10]``, probabilities proportional to ``S ** scale``,
  i.e. logits ``= scale * log S`` (PMAT's public code, NUDT-BI-MARL/PMAT, has ``scale = 1``);
* ``"logit"``: ``S = x`` unbounded, logits ``= scale * x`` (``scale`` is an inverse temperature).
"""

from __future__ import annotations

import torch as th
from torch import nn

from sb3_rpmat.nn.attention import MultiHeadAttention
from sb3_rpmat.nn.encoder import mlp
from sb3_rpmat.nn.init import mat_init_

SCORE_FORMS = ("paper", "pmat", "logit")


def priority_scores(raw: th.Tensor, form: str) -> th.Tensor:
    """The scores ``S`` of a scorer's raw output ``x`` ``(batch, n)`` in one of :data:`SCORE_FORMS`."""
    if form == "paper":
        return th.sigmoid(raw)  # Eq 10
    if form == "pmat":
        return th.sigmoid(raw).mul(9.0).add(1.0)
    if form == "logit":
        return raw
    raise ValueError(f"score_form must be one of {SCORE_FORMS}, got {form!r}")


def order_logits(scores: th.Tensor, form: str, scale: float) -> th.Tensor:
    """The Plackett-Luce logits (Eq 11) of scores ``S`` ``(batch, n)`` in one of :data:`SCORE_FORMS`."""
    if form == "pmat":
        return scores.log().mul(scale)  # probabilities proportional to S ** scale
    if form not in SCORE_FORMS:
        raise ValueError(f"score_form must be one of {SCORE_FORMS}, got {form!r}")
    return scale * scores


class RGCA(nn.Module):
    """Role-Guided Cross-Attention scorer.

    :param role_dim: size of the role vectors ``g`` (the query input)
    :param n_embd: size of the observation representations
    :param n_head: attention heads
    """

    def __init__(self, role_dim: int, n_embd: int, n_head: int = 1) -> None:
        super().__init__()
        self.attn = MultiHeadAttention(role_dim, n_embd, n_embd, n_head)
        self.mlp = mlp(n_embd, 1, n_embd)

    def forward(self, roles: th.Tensor, o_hat: th.Tensor, alive: th.Tensor | None = None) -> th.Tensor:
        """:param roles: ``(batch, n_agents, role_dim)``; :param o_hat: ``(batch, n_agents, n_embd)``.

        :param alive: ``(batch, n_agents)``: only living agents' observations are keys (``None``: all)
        :return: raw priorities ``x`` (Eq 10 before the sigmoid), ``(batch, n_agents)``
        """
        living = None if alive is None else alive > 0.5
        key_mask = None if living is None or bool(living.all()) else living
        att = self.attn(roles, o_hat, key_mask=key_mask)  # Eq 8-9, (batch, n_agents, n_embd)
        return self.mlp(att + o_hat).squeeze(-1)  # Eq 10's MLP


class ObservationScorer(nn.Module):
    """PMAT's scorer: raw priorities from the observation representations alone.

    As PMAT's public code (NUDT-BI-MARL/PMAT): ``LayerNorm``, then ``n_layer`` times
    ``Linear -> GELU -> LayerNorm``, then ``Linear(n_embd, 1)``; MAT's initialisation (orthogonal,
    the ReLU gain before an activation, gain 0.01 on the output), so that the scores start equal.

    :param n_embd: size of the observation representations
    :param n_layer: hidden layers
    """

    def __init__(self, n_embd: int, n_layer: int = 2) -> None:
        super().__init__()
        layers: list[nn.Module] = [nn.LayerNorm(n_embd)]
        for _ in range(n_layer):
            layers += [nn.Linear(n_embd, n_embd), nn.GELU(), nn.LayerNorm(n_embd)]
        self.mlp = nn.Sequential(*layers, nn.Linear(n_embd, 1))
        mat_init_(self)

    def forward(self, roles: th.Tensor | None, o_hat: th.Tensor, alive: th.Tensor | None = None) -> th.Tensor:
        """:return: raw priorities ``(batch, n_agents)`` (``roles`` and ``alive`` are ignored: no attention)."""
        return self.mlp(o_hat).squeeze(-1)
