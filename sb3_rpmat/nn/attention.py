"""Multi-head attention with an optional causal mask, and its folded form for incremental decoding.

:meth:`MultiHeadAttention.folded` refolds the layer's weights into an equivalent set that needs
fewer tensor operations per decoded position (see :mod:`sb3_rpmat.nn.incremental`):

* the attention scale ``1/sqrt(head_dim)`` goes into the query weights;
* each head's value projection is composed with its slice of the output projection,
  ``V'_h = W_o,h (W_v,h x + b_v,h)``: attention weights sum to one, so
  ``sum_i a_i W_o,h v_i = sum_i a_i V'_h,i`` and the output bias can ride on head 0's ``V'``.
  Attention + output projection + residual is then ``scores -> softmax -> one baddbmm``;
* keys and folded values come out of one matmul.

:class:`AttentionCache` keeps those keys and values for the positions decoded so far.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch as th
import torch.nn.functional as F
from torch import nn


class FoldedAttention(NamedTuple):
    """A :class:`MultiHeadAttention`'s weights refolded for incremental decoding."""

    query: tuple[th.Tensor, th.Tensor]  # scaled query weight (n_head * head_dim, query_dim) and bias
    key_value: tuple[th.Tensor, th.Tensor]  # keys, then folded values: (n_head * (head_dim + n_embd), kv_dim)
    n_head: int
    head_dim: int
    n_embd: int

    def cache(self, batch: int, n: int, like: th.Tensor) -> AttentionCache:
        """An empty key/value cache for ``n`` positions of ``batch`` rows (dtype and device of ``like``)."""
        return AttentionCache(self.n_head, self.head_dim, self.n_embd, batch, n, like)


class MultiHeadAttention(nn.Module):
    """Scaled dot-product attention (Eq 9) with separate query and key/value inputs.

    :param query_dim: size of the query input
    :param kv_dim: size of the key/value input
    :param n_embd: model width (split across heads)
    :param n_head: number of heads
    """

    def __init__(self, query_dim: int, kv_dim: int, n_embd: int, n_head: int) -> None:
        super().__init__()
        if n_embd % n_head:
            raise ValueError(f"n_embd={n_embd} must be divisible by n_head={n_head}")
        self.n_head = n_head
        self.head_dim = n_embd // n_head
        self.query = nn.Linear(query_dim, n_embd)
        self.key_value = nn.Linear(kv_dim, 2 * n_embd)
        self.proj = nn.Linear(n_embd, n_embd)

    def _heads(self, x: th.Tensor) -> th.Tensor:
        # (batch, length, n_embd) -> (batch, n_head, length, head_dim)
        b, length, _ = x.shape
        return x.view(b, length, self.n_head, self.head_dim).transpose(1, 2)

    def _merge(self, x: th.Tensor) -> th.Tensor:
        b, _, length, _ = x.shape
        return self.proj(x.transpose(1, 2).reshape(b, length, self.n_head * self.head_dim))

    def project_queries(self, query_in: th.Tensor) -> th.Tensor:
        """Queries for every position at once: ``(batch, length, query_dim)`` -> heads."""
        return self._heads(self.query(query_in))

    def forward(
        self, query_in: th.Tensor, kv_in: th.Tensor, causal: bool = False, key_mask: th.Tensor | None = None
    ) -> th.Tensor:
        """:param query_in: ``(batch, Lq, query_dim)``; :param kv_in: ``(batch, Lk, kv_dim)``.

        :param key_mask: ``(batch, Lk)`` bool, the keys that may be attended to (``None``: all; a
            row with none attends to all, so that it stays finite); not with ``causal``
        :return: ``(batch, Lq, n_embd)``
        """
        q = self.project_queries(query_in)
        k, v = self._split_kv(kv_in)
        attn_mask = None
        if key_mask is not None:
            if causal:
                raise ValueError("key_mask and causal attention together are not supported")
            key_mask = key_mask.bool()
            key_mask = key_mask | ~key_mask.any(-1, keepdim=True)
            attn_mask = key_mask[:, None, None, :]  # (batch, 1, 1, Lk)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, is_causal=causal)
        return self._merge(out)

    def _split_kv(self, kv_in: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        k, v = self.key_value(kv_in).chunk(2, dim=-1)
        return self._heads(k), self._heads(v)

    def folded(self) -> FoldedAttention:
        """The weights refolded for incremental decoding (module docstring): scaled queries; keys
        and, per head, the value projection composed with the output projection (its bias on head 0)."""
        n_embd, hd = self.proj.out_features, self.head_dim
        scale = 1.0 / math.sqrt(hd)
        w_v, b_v = self.key_value.weight[n_embd:], self.key_value.bias[n_embd:]  # heads contiguous
        weights, biases = [self.key_value.weight[:n_embd]], [self.key_value.bias[:n_embd]]
        for h in range(self.n_head):
            w_o = self.proj.weight[:, h * hd : (h + 1) * hd]  # (n_embd, hd)
            weights.append(w_o @ w_v[h * hd : (h + 1) * hd])
            biases.append(w_o @ b_v[h * hd : (h + 1) * hd] + (self.proj.bias if h == 0 else 0.0))
        return FoldedAttention((self.query.weight * scale, self.query.bias * scale),
                               (th.cat(weights), th.cat(biases)), self.n_head, hd, n_embd)


class AttentionCache:
    """One attention layer's keys and folded values over the positions decoded so far.

    Heads are folded into the batch: keys ``(batch * n_head, n, head_dim)``, values
    ``(batch * n_head, n, n_embd)`` (already through the output projection). With one head
    (MAT's setting) keys and values share a buffer, so a position is stored with one copy.
    """

    def __init__(self, n_head: int, head_dim: int, n_embd: int, batch: int, n: int, like: th.Tensor) -> None:
        self.batch, self.n_head, self.head_dim, self.n_embd = batch, n_head, head_dim, n_embd
        b, h, hd, d = batch, n_head, head_dim, n_embd
        if h == 1:
            buffer = like.new_empty(b, 2, n, d)
            keys, values = buffer[:, 0], buffer[:, 1]
            self.slots = buffer.unbind(2)  # per position (batch, 2, n_embd): key, value
        else:
            keys, values = like.new_empty(b, h, n, hd), like.new_empty(b, h, n, d)
            self.key_slots, self.value_slots = keys.unbind(2), values.unbind(2)  # (batch, h, hd / n_embd)
            keys, values = keys.view(b * h, n, hd), values.view(b * h, n, d)
        self.keys_t = [keys.narrow(1, 0, k + 1).transpose(1, 2) for k in range(n)]  # (BH, hd, k+1)
        self.values = [values.narrow(1, 0, k + 1) for k in range(n)]  # (BH, k+1, n_embd)

    def attend(self, k: int, query: th.Tensor, key_value: th.Tensor, residual: th.Tensor) -> th.Tensor:
        """Store position ``k``'s key and value, attend over positions ``0..k``, add ``residual``.

        :param query: ``(batch, 1, n_head * head_dim)``, scaled
        :param key_value: ``(batch, 1, n_head * (head_dim + n_embd))``: keys, then folded values
        :param residual: ``(batch, 1, n_embd)``
        :return: ``residual + attention output``, ``(batch, 1, n_embd)``
        """
        b, h, hd, d = self.batch, self.n_head, self.head_dim, self.n_embd
        if h == 1:
            self.slots[k].copy_(key_value.view(b, 2, d))
            weights = th.softmax(th.bmm(query, self.keys_t[k]), dim=-1)  # (batch, 1, k+1)
            return th.baddbmm(residual, weights, self.values[k])
        key, value = key_value.split((h * hd, h * d), dim=-1)
        self.key_slots[k].copy_(key.view(b, h, hd))
        self.value_slots[k].copy_(value.view(b, h, d))
        weights = th.softmax(th.bmm(query.reshape(b * h, 1, hd), self.keys_t[k]), dim=-1)  # (BH, 1, k+1)
        return residual + th.bmm(weights, self.values[k]).view(b, 1, h, d).sum(2)
