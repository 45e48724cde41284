"""The Plackett-Luce distribution over agent orders (Eq 11).

For scores ``s`` (one per agent) and a permutation ``sigma``::

    P(sigma | s) = prod_k exp(s_sigma(k)) / sum_{m >= k} exp(s_sigma(m))

Everything is computed in log space: ``log P = sum_k [s_sigma(k) - logsumexp_{m>=k} s_sigma(m)]``,
the inner term being a reversed ``logcumsumexp``. Sampling uses the Gumbel-top-k trick, which
gives exact Plackett-Luce samples: ``argsort(s + Gumbel, descending)``.

The paper feeds sigmoid scores in (0, 1) straight into Eq 11, so ``exp(s)`` lies in (1, e) and
orders stay close to uniform; :class:`PlackettLuce` takes the *logits* (``score_scale * s`` in
the policy) so that a temperature can be put in front. :func:`min_entropy_share` gives the
lowest entropy a box of logits can reach.

Agents that have left the episode (``valid`` False) take no part: the living are ordered first
and the dead after them in index order, and the dead contribute no factor to the probability or
the entropy. So the order is a Plackett-Luce permutation of the living, followed by a fixed tail.
"""

from __future__ import annotations

import itertools
import math
from functools import lru_cache

import torch as th

from sb3_rpmat.common.action_distributions import sample_gumbel

#: Largest number of agents for which the entropy is computed exactly by enumeration (5! = 120).
EXACT_ENTROPY_MAX_AGENTS = 5


@lru_cache(maxsize=8)
def _all_permutations(n: int) -> th.Tensor:
    return th.tensor(list(itertools.permutations(range(n))), dtype=th.long)


#: the logit given to left-out items: finite, so that no ``inf - inf`` reaches a gradient
_OUT = -1e9


class PlackettLuce:
    """Plackett-Luce over permutations of ``n`` items, batched.

    :param logits: ``(batch, n)`` log-weights; item ``i`` is picked next with probability
        proportional to ``exp(logits[i])`` among the items not yet placed.
    :param valid: ``(batch, n)`` bool, the items that take part (``None``: all); the others are
        placed after them, in index order, with probability one
    """

    def __init__(self, logits: th.Tensor, valid: th.Tensor | None = None) -> None:
        if logits.dim() != 2:
            raise ValueError(f"PlackettLuce expects logits of shape (batch, n), got {tuple(logits.shape)}")
        if valid is not None and valid.shape != logits.shape:
            raise ValueError(f"valid has shape {tuple(valid.shape)}, the logits {tuple(logits.shape)}")
        self.valid = None if valid is None or bool(valid.all()) else valid.bool()
        self.logits = logits

    @property
    def n(self) -> int:
        return self.logits.shape[-1]

    def _masked(self, logits: th.Tensor) -> th.Tensor:
        return logits if self.valid is None else logits.masked_fill(~self.valid, _OUT)

    def log_prob(self, order: th.Tensor, places: int | None = None) -> th.Tensor:
        """Exact log-probability of each order (of its valid items' places).

        :param order: ``(batch, n)`` or ``(batch, n_orders, n)``: ``order[..., k]`` is the item at position k
        :param places: ``None``: the whole order; ``k``: its first ``k`` places only, the
            probability of the top-k list ``order[..., :k]`` (the later places marginalised out)
        :return: ``(batch,)`` or ``(batch, n_orders)``
        """
        logits = self._masked(self.logits)
        if order.dim() == 3:
            logits = logits.unsqueeze(1).expand(*order.shape)
        placed = logits.gather(-1, order)  # s_sigma(k)
        # logsumexp over the items still unplaced at step k = reversed logcumsumexp
        tail = th.logcumsumexp(placed.flip(-1), dim=-1).flip(-1)
        terms = placed - tail
        if self.valid is not None:
            valid = self.valid if order.dim() == 2 else self.valid.unsqueeze(1).expand(*order.shape)
            terms = terms * valid.gather(-1, order)  # a left-out item's place is no choice
        if places is not None and places < self.n:
            terms = terms[..., :places]
        return terms.sum(-1)

    def _sorted(self, keys: th.Tensor) -> th.Tensor:
        """Items by decreasing key, the left-out ones last in index order."""
        if self.valid is not None:
            keys = keys.masked_fill(~self.valid, float("-inf"))
        return th.argsort(keys, dim=-1, descending=True, stable=True)

    def sample(self) -> th.Tensor:
        """Exact sample (Gumbel-top-k). :return: ``(batch, n)`` long."""
        return self._sorted(self.logits + sample_gumbel(self.logits))

    def mode(self) -> th.Tensor:
        """The most probable order: items sorted by decreasing logit."""
        return self._sorted(self.logits)

    def n_valid(self) -> th.Tensor:
        """Items taking part per row, ``(batch,)`` long."""
        if self.valid is None:
            return th.full(self.logits.shape[:1], self.n, dtype=th.long, device=self.logits.device)
        return self.valid.sum(-1)

    def max_entropy(self) -> th.Tensor:
        """``log m!`` for ``m`` items taking part: the entropy of uniform orders, ``(batch,)``."""
        return th.lgamma(self.n_valid().to(self.logits.dtype) + 1)

    def get_order(self, deterministic: bool = False) -> th.Tensor:
        return self.mode() if deterministic else self.sample()

    def exact_entropy(self) -> th.Tensor:
        """Entropy by enumerating all n! orders (only for small n). :return: ``(batch,)``"""
        if self.n > EXACT_ENTROPY_MAX_AGENTS:
            raise ValueError(f"exact entropy enumerates n! orders; n={self.n} > {EXACT_ENTROPY_MAX_AGENTS}")
        perms = _all_permutations(self.n).to(self.logits.device).unsqueeze(0).expand(self.logits.shape[0], -1, -1)
        log_p = self.log_prob(perms)
        p_log_p = log_p.exp() * log_p
        if self.valid is not None:  # only the orders that can occur: valid items first, the rest in index order
            p_log_p = p_log_p * _possible(perms, self.valid).to(p_log_p.dtype)
        return -p_log_p.sum(-1)

    def chain_entropy(self, order: th.Tensor) -> th.Tensor:
        """Sum of the per-step categorical entropies along ``order`` (chain rule).

        With ``order`` a sample from this distribution it is an unbiased estimate of the entropy.

        :param order: ``(batch, n)``
        :return: ``(batch,)``
        """
        placed = self.logits.gather(-1, order)  # (batch, n) logits in placement order
        n = self.n
        # remaining[k, m] = 1 when item at position m is still unplaced at step k (m >= k)
        remaining = th.ones(n, n, dtype=th.bool, device=placed.device).triu()
        if self.valid is not None:  # a left-out item is no candidate, and its place no choice
            valid_placed = self.valid.gather(-1, order)  # (batch, n)
            remaining = remaining & valid_placed.unsqueeze(1) & valid_placed.unsqueeze(2)
        # a finite fill keeps the backward pass NaN-free (0 * -inf would poison the gradient)
        step_logits = placed.unsqueeze(1).expand(-1, n, -1).masked_fill(~remaining, -1e9)
        log_p = th.log_softmax(step_logits, dim=-1)  # (batch, n_steps, n)
        p_log_p = th.where(remaining, log_p.exp() * log_p, th.zeros_like(log_p))
        return -p_log_p.sum((-1, -2))

    def entropy(self, order: th.Tensor | None = None) -> th.Tensor:
        """Exact entropy for ``n <= 5``, otherwise the chain-rule estimate along ``order``.

        :param order: ``(batch, n)`` orders to estimate along; sampled when ``None``
        """
        if self.n <= EXACT_ENTROPY_MAX_AGENTS:
            return self.exact_entropy()
        return self.chain_entropy(self.sample() if order is None else order)


def _possible(perms: th.Tensor, valid: th.Tensor) -> th.Tensor:
    """``(batch, P)`` bool: the orders ``perms`` ``(batch, P, n)`` that put every valid item
    before every left-out one, and the left-out ones in index order (``valid`` bool)."""
    placed = valid.unsqueeze(1).expand(*perms.shape).gather(-1, perms)  # (batch, P, n)
    grouped = (placed[..., :-1] >= placed[..., 1:]).all(-1)
    both_out = ~placed[..., :-1] & ~placed[..., 1:]
    in_index_order = (~both_out | (perms[..., :-1] < perms[..., 1:])).all(-1)
    return grouped & in_index_order


def min_entropy_share(n: int, low: float, high: float, restarts: int = 16, steps: int = 300, seed: int = 0) -> float:
    """The lowest Plackett-Luce entropy over logits in ``[low, high]``, as a share of ``log n!``.

    Found by gradient descent on the exact entropy from ``restarts`` random starts (logits
    ``low + (high - low) sigmoid(p)``); ``high = inf`` (unbounded logits) gives 0. ``n <= 8``.
    """
    if high == float("inf") or low == float("-inf"):
        return 0.0
    if n > 8:
        raise ValueError(f"min_entropy_share enumerates n! orders; n={n} > 8")
    generator = th.Generator().manual_seed(seed)
    raw = (th.randn(restarts, n, generator=generator, dtype=th.float64) * 3).requires_grad_()
    optimizer = th.optim.Adam([raw], lr=0.1)
    perms = _all_permutations(n).unsqueeze(0).expand(restarts, -1, -1)
    entropy = th.zeros(restarts, dtype=th.float64)
    for _ in range(steps):
        dist = PlackettLuce(low + (high - low) * th.sigmoid(raw))
        log_p = dist.log_prob(perms)
        entropy = -(log_p.exp() * log_p).sum(-1)
        optimizer.zero_grad()
        entropy.sum().backward()
        optimizer.step()
    return float(entropy.detach().min()) / math.lgamma(n + 1)
