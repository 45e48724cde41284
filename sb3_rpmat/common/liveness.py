"""Whether the order and the roles take part: diagnostics of sampled orders and role assignments.

Pure functions on the tensors a rollout (or an evaluation run) already has: the Plackett-Luce
logits of the priority scores, the order acted in, the role vectors fed to RGCA, the noise-free
role distributions and the alive mask. :class:`~sb3_rpmat.rollout.RolloutMixin` logs them once
per rollout (``order/...`` and ``roles/...`` in TensorBoard), ``evaluate.py --orders`` prints
them over its episodes, and :mod:`sb3_rpmat.analysis.liveness` reads the logged ones back from a
run folder.

``order/`` (over the living agents of each step; steps with fewer than two are left out):

* ``entropy_share``: the order distribution's entropy as a share of ``log m!`` for ``m`` living
  agents (1: uniform orders; exact for ``n <= 5``, else the chain-rule estimate along the orders
  acted in);
* ``first_prob``: the mean probability of the most likely first agent (``1/m``: no preference);
* ``greedy_share``: share of steps whose order equals the greedy one (the most probable order).

``roles/``, on the role vectors ``g`` fed to RGCA (Gumbel-perturbed while sampling):

* ``usage_entropy_share``: entropy of the mean role vector over alive agent-steps, as a share of
  ``log d`` (1: every role used equally, 0: one role);
* ``active``: how many roles hold at least :data:`ACTIVE_SHARE` of the alive agent-steps (each
  agent-step counted for its largest role entry);
* ``score_<r>``: the mean priority score of the alive agent-steps holding role ``r`` (NaN: none).

and on the noise-free role distributions ``p = softmax(L)``, which noise cannot fake (roles that
only the Gumbel noise tells apart score 0 on both):

* ``info`` and ``info_share``: the mutual information between the role and the agent-step,
  ``I = H(E p) - E H(p)``, in nats and as a share of ``log d``;
* ``purity``: per agent, the largest entry of its mean ``p`` over the steps, averaged over agents
  (1: each agent always holds one role; ``1/d``: none).
"""

from __future__ import annotations

import math

import torch as th

from sb3_rpmat.nn.role_encoder import role_information
from sb3_rpmat.plackett_luce import PlackettLuce

#: a role counts as active when it holds at least this share of the alive agent-steps
ACTIVE_SHARE = 0.05


@th.no_grad()
def order_liveness(logits: th.Tensor, order: th.Tensor, alive: th.Tensor | None = None) -> dict[str, float]:
    """``order/`` diagnostics of Plackett-Luce ``logits`` ``(N, n)`` and the orders acted in ``(N, n)``.

    :param alive: ``(N, n)``: the order is over the living (``None``: all)
    """
    living = th.ones_like(order, dtype=th.bool) if alive is None else alive > 0.5
    rows = living.sum(-1) >= 2
    if not bool(rows.any()):
        return {}
    logits, order, living = logits[rows], order[rows], living[rows]
    dist = PlackettLuce(logits.double(), living)
    first = th.softmax(logits.double().masked_fill(~living, float("-inf")), -1)
    out = {
        "first_prob": float(first.max(-1).values.mean()),
        "greedy_share": float((order == dist.mode()).all(-1).double().mean()),
        "entropy_share": float((dist.entropy(order) / dist.max_entropy()).mean()),
    }
    return out


@th.no_grad()
def role_information_terms(probs: th.Tensor, alive: th.Tensor) -> dict[str, float]:
    """``info``, ``info_share`` and ``purity`` of noise-free role distributions ``(N, n, d)``
    over alive ``(N, n)`` agent-steps (module docstring)."""
    d = probs.shape[-1]
    weight = (alive > 0.5).double()
    p = probs.double()
    if weight.sum() < 1:
        return {}
    info = float(role_information(p.clamp_min(1e-12).log(), weight))  # softmax(log p) = p
    per_agent_steps = weight.sum(0)  # (n,)
    present = per_agent_steps > 0
    agent_mean = (p * weight.unsqueeze(-1)).sum(0) / per_agent_steps.clamp_min(1).unsqueeze(-1)  # (n, d)
    purity = float(agent_mean.max(-1).values[present].mean())
    return {"info": info, "info_share": info / math.log(d) if d > 1 else 0.0, "purity": purity}


@th.no_grad()
def role_liveness(
    roles: th.Tensor, alive: th.Tensor, scores: th.Tensor | None = None, probs: th.Tensor | None = None
) -> dict[str, float]:
    """``roles/`` diagnostics of role vectors ``(N, n, d)`` over alive ``(N, n)`` agent-steps.

    :param scores: ``(N, n)`` priority scores, for the mean score per role (``None``: left out)
    :param probs: ``(N, n, d)`` noise-free role distributions, for ``info``, ``info_share`` and
        ``purity`` (``None``: left out)
    """
    d = roles.shape[-1]
    live = alive > 0.5
    g = roles[live].double()  # (M, d)
    if not len(g):
        return {}
    mean = g.mean(0)
    entropy = float(-(mean * mean.clamp_min(1e-12).log()).sum())
    held = g.argmax(-1)  # (M,)
    share = th.bincount(held, minlength=d).double() / len(held)
    out = {"usage_entropy_share": entropy / math.log(d) if d > 1 else 0.0,
           "active": float((share >= ACTIVE_SHARE).sum())}
    if scores is not None:
        s = scores[live].double()
        for r in range(d):
            picked = held == r
            out[f"score_{r}"] = float(s[picked].mean()) if picked.any() else float("nan")
    if probs is not None:
        out.update(role_information_terms(probs, alive))
    return out


def liveness(
    logits: th.Tensor | None, order: th.Tensor, roles: th.Tensor | None, alive: th.Tensor,
    scores: th.Tensor | None = None, probs: th.Tensor | None = None,
) -> dict[str, float]:
    """Both groups as ``{"order/<name>": v, "roles/<name>": v}``; a group whose input is ``None`` is left out.

    :param logits: ``(N, n)`` the order's Plackett-Luce logits (``None``: no learned order)
    :param order: ``(N, n)`` the orders acted in
    :param roles: ``(N, n, d)`` the role vectors fed to RGCA (``None``: no roles)
    :param alive: ``(N, n)``
    :param scores: ``(N, n)`` priority scores
    :param probs: ``(N, n, d)`` noise-free role distributions (``None``: no role information terms)
    """
    out: dict[str, float] = {}
    if logits is not None:
        out.update({f"order/{k}": v for k, v in order_liveness(logits, order, alive).items()})
    if roles is not None:
        out.update({f"roles/{k}": v for k, v in role_liveness(roles, alive, scores, probs).items()})
    return out


class LivenessRecorder:
    """Collects what each rollout step already computed; :meth:`summary` turns it into :func:`liveness`.

    :param learns_order: the policy's order comes from its scores (else no ``order/`` group)
    """

    def __init__(self, learns_order: bool) -> None:
        self.learns_order = learns_order
        self.parts: list[tuple[th.Tensor | None, th.Tensor, th.Tensor | None, th.Tensor, th.Tensor | None]] = []

    def add(
        self, scores: th.Tensor | None, order: th.Tensor, roles: th.Tensor | None, alive: th.Tensor,
        probs: th.Tensor | None = None,
    ) -> None:
        """One step of some envs: scores ``(E, n)``, order ``(E, n)``, roles ``(E, n, d)``, alive
        ``(E, n)``, noise-free role distributions ``(E, n, d)``."""
        self.parts.append((scores, order, roles, alive, probs))

    def summary(self, to_logits) -> dict[str, float]:
        """:param to_logits: the policy's map from scores to Plackett-Luce logits (``RPMATPolicy.order_logits``)."""
        if not self.parts:
            return {}
        scores_parts, orders, roles_parts, alive, probs_parts = zip(*self.parts)
        order = th.cat(orders)
        scores = None if scores_parts[0] is None else th.cat(scores_parts)  # type: ignore[arg-type]
        roles = None if roles_parts[0] is None else th.cat(roles_parts)  # type: ignore[arg-type]
        probs = None if probs_parts[0] is None else th.cat(probs_parts)  # type: ignore[arg-type]
        logits = to_logits(scores) if self.learns_order and scores is not None else None
        return liveness(logits, order, roles, th.cat(alive).to(order.device), scores, probs)


