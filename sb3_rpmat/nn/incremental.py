"""Incremental decoding of :class:`~sb3_rpmat.nn.decoder.OrderedDecoder`: one position at a time.

At rollout sizes (a few envs, n <= 32, n_embd 64) a decoding position costs the number of
tensor operations it dispatches (a few microseconds each on a CPU), not their arithmetic. So
the decoder's weights are refolded into an equivalent set that needs fewer operations per
position (once per rollout, inside :meth:`OrderedDecoder.fixed_weights`; otherwise at every
``generate`` call), and each attention layer keeps the keys and values of earlier positions:

* the attention scale ``1/sqrt(head_dim)`` goes into the query weights;
* each head's value projection is composed with its slice of the output projection,
  ``V'_h = W_o,h (W_v,h x + b_v,h)``: attention weights sum to one, so
  ``sum_i a_i W_o,h v_i = sum_i a_i V'_h,i`` and the output bias can ride on head 0's ``V'``.
  Attention + output projection + residual is then ``scores -> softmax -> one baddbmm``;
* self-attention's query, key and ``V'`` projections are one matmul, cross-attention's key and
  ``V'`` another; the cross-attention queries (from the encoder) are computed for all
  positions at once;
* every tensor of a position stays ``(batch, 1, ...)``, so no reshapes are dispatched;
* a discrete action's token embedding (Linear -> GELU -> LayerNorm of a one-hot) is a table
  lookup; the start token's is computed once.

The numbers equal the module pass (:meth:`OrderedDecoder.features`) up to float rounding
(``tests/test_rpmat.py`` compares them, with the recompute mode and the teacher-forced pass).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, cast

import torch as th
import torch.nn.functional as F
from torch import nn

if TYPE_CHECKING:
    from sb3_rpmat.nn.attention import MultiHeadAttention
    from sb3_rpmat.nn.decoder import DecoderBlock, OrderedDecoder

#: ``step(k, previous_action) -> action-head output (batch, 1, A)`` of one decoding position; the
#: previous action is ``(batch, 1)`` (discrete) or ``(batch, 1, A)``, ``None`` at position 0
StepFn = Callable[[int, "th.Tensor | None"], th.Tensor]


def _value_out(attn: MultiHeadAttention) -> tuple[th.Tensor, th.Tensor]:
    """Per-head value projection composed with the output projection, stacked over heads.

    :return: weight ``(n_head * n_embd, kv_dim)`` and bias ``(n_head * n_embd,)``; the output
        bias is added to head 0's bias
    """
    n_embd, hd = attn.proj.out_features, attn.head_dim
    w_v = attn.key_value.weight[n_embd:]  # (n_embd, kv_dim), heads contiguous
    b_v = attn.key_value.bias[n_embd:]
    weights, biases = [], []
    for h in range(attn.n_head):
        w_o = attn.proj.weight[:, h * hd : (h + 1) * hd]  # (n_embd, hd)
        weights.append(w_o @ w_v[h * hd : (h + 1) * hd])
        biases.append(w_o @ b_v[h * hd : (h + 1) * hd] + (attn.proj.bias if h == 0 else 0.0))
    return th.cat(weights), th.cat(biases)


class _Attention:
    """One attention layer's keys and folded values over the positions decoded so far.

    Heads are folded into the batch: keys ``(batch * n_head, n, head_dim)``, values
    ``(batch * n_head, n, n_embd)`` (already through the output projection). With one head
    (MAT's setting) keys and values share a buffer, so a position is stored with one copy.
    """

    def __init__(self, attn: MultiHeadAttention, batch: int, n: int, like: th.Tensor) -> None:
        self.batch, self.n_head, self.head_dim = batch, attn.n_head, attn.head_dim
        self.n_embd = attn.proj.out_features
        b, h, hd, d = batch, self.n_head, self.head_dim, self.n_embd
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


class _Block:
    """A :class:`~sb3_rpmat.nn.decoder.DecoderBlock` with refolded weights and its two caches.

    Weights are held as plain tensors (``nn.Module`` attribute lookups cost a microsecond each).
    """

    def __init__(self, block: DecoderBlock, batch: int, n: int, like: th.Tensor) -> None:
        sa, ca = block.self_attn, block.cross_attn
        n_embd = sa.proj.out_features
        scale_sa, scale_ca = 1.0 / math.sqrt(sa.head_dim), 1.0 / math.sqrt(ca.head_dim)
        v_w, v_b = _value_out(sa)
        self.sa = (th.cat([sa.query.weight * scale_sa, sa.key_value.weight[:n_embd], v_w]),
                   th.cat([sa.query.bias * scale_sa, sa.key_value.bias[:n_embd], v_b]))
        self.sa_split = (n_embd, self.sa[0].shape[0] - n_embd)  # query, then keys and folded values
        v_w, v_b = _value_out(ca)
        self.ca = (th.cat([ca.key_value.weight[:n_embd], v_w]), th.cat([ca.key_value.bias[:n_embd], v_b]))
        self.ca_query = (ca.query.weight * scale_ca, ca.query.bias * scale_ca)
        self.ln1, self.ln2, self.ln3 = _norm_args(block.ln1), _norm_args(block.ln2), _norm_args(block.ln3)
        first, second = cast(nn.Linear, block.mlp[0]), cast(nn.Linear, block.mlp[2])
        self.mlp_in, self.mlp_out = (first.weight, first.bias), (second.weight, second.bias)
        self.gelu = cast(nn.GELU, block.mlp[1]).approximate
        self.self_attn = _Attention(sa, batch, n, like)
        self.cross_attn = _Attention(ca, batch, n, like)
        self.cross_queries: tuple[th.Tensor, ...] = ()

    def start(self, enc: th.Tensor) -> None:
        """Cross-attention queries of all positions (they come from the encoder)."""
        queries = F.linear(enc, *self.ca_query)  # (batch, n, n_embd)
        self.cross_queries = queries.transpose(0, 1).unsqueeze(2).contiguous().unbind(0)  # per position (B, 1, d)

    def step(self, k: int, x: th.Tensor, enc_k: th.Tensor) -> th.Tensor:
        """The block at position ``k``: ``x`` and ``enc_k`` are ``(batch, 1, n_embd)``."""
        q, key_value = F.linear(x, *self.sa).split(self.sa_split, dim=-1)
        x = F.layer_norm(self.self_attn.attend(k, q, key_value, x), *self.ln1)
        x = F.layer_norm(self.cross_attn.attend(k, self.cross_queries[k], F.linear(x, *self.ca), enc_k), *self.ln2)
        hidden = F.gelu(F.linear(x, *self.mlp_in), approximate=self.gelu)
        return F.layer_norm(x + F.linear(hidden, *self.mlp_out), *self.ln3)


def _norm_args(ln: nn.LayerNorm) -> tuple:
    """``F.layer_norm``'s arguments after the input."""
    return ln.normalized_shape, ln.weight, ln.bias, ln.eps


class IncrementalDecoder:
    """An :class:`~sb3_rpmat.nn.decoder.OrderedDecoder`'s refolded weights and caches for one
    batch size and number of agents (see :func:`incremental` for when it is reused)."""

    def __init__(self, decoder: OrderedDecoder, batch: int, n: int, like: th.Tensor) -> None:
        self.blocks = [_Block(cast("DecoderBlock", block), batch, n, like) for block in decoder.blocks]
        embed = cast(nn.Linear, decoder.token_embed[0])
        self.embed_gelu = cast(nn.GELU, decoder.token_embed[1]).approximate
        self.ln_in = _norm_args(decoder.ln_in)
        n_actions = decoder.action_dim
        # the start token [0, ..., 0, 1] picks the start flag's column
        self.start = self._embed(embed.weight[:, n_actions]).expand(batch, 1, -1).contiguous()
        # an action token's start flag is 0; a one-hot action picks one column: tabulate them all
        self.table = self._embed(embed.weight[:, :n_actions].t()) if decoder.discrete else None  # (A, n_embd)
        self.action_weight = None if decoder.discrete else embed.weight[:, :n_actions].contiguous()
        head = cast(nn.Linear, decoder.head[0])
        self.head = (head.weight, head.bias)
        self.head_gelu = cast(nn.GELU, decoder.head[1]).approximate
        self.head_norm = _norm_args(cast(nn.LayerNorm, decoder.head[2]))
        out_layer = cast(nn.Linear, decoder.action_head.net)
        self.out = (out_layer.weight, out_layer.bias)

    def _embed(self, pre: th.Tensor) -> th.Tensor:
        """Token features from the embedding's pre-activations: ``LN(GELU(.))``."""
        return F.layer_norm(F.gelu(pre, approximate=self.embed_gelu), *self.ln_in)

    def embed_action(self, action: th.Tensor) -> th.Tensor:
        if self.table is not None:
            return F.embedding(action, self.table)
        return self._embed(F.linear(action, cast(th.Tensor, self.action_weight)))

    def steps(self, enc: th.Tensor) -> StepFn:
        """The step function for one ``generate`` call on ``enc`` ``(batch, n, n_embd)`` (order positions)."""
        for block in self.blocks:
            block.start(enc)
        enc_at = enc.transpose(0, 1).unsqueeze(2).contiguous().unbind(0)  # per position (batch, 1, n_embd)
        blocks, start, embed_action = self.blocks, self.start, self.embed_action
        head, head_gelu, head_norm, out = self.head, self.head_gelu, self.head_norm, self.out

        def step(k: int, previous: th.Tensor | None) -> th.Tensor:
            x = start if previous is None else embed_action(previous)
            for block in blocks:
                x = block.step(k, x, enc_at[k])
            x = F.layer_norm(F.gelu(F.linear(x, *head), approximate=head_gelu), *head_norm)
            return F.linear(x, *out)

        return step


def incremental(decoder: OrderedDecoder, enc: th.Tensor) -> StepFn:
    """The step function of :meth:`OrderedDecoder.generate`'s ``mode="cache"`` on ``enc``.

    The weights are refolded at every call, except inside
    :meth:`OrderedDecoder.fixed_weights` (a rollout), where the folded weights and caches of
    the first call are reused by the calls with the same batch size and number of agents.
    (Parameter version counters cannot tell when to refold: fused optimizers do not bump them.)

    :param enc: ``(batch, n, n_embd)`` encoder representations in order positions
    """
    batch, n, _ = enc.shape
    key = (batch, n, enc.dtype, enc.device)  # what the caches depend on besides the weights
    kept = decoder.kept_incremental
    state = None if kept is None else kept.get(key)
    if state is None:
        state = IncrementalDecoder(decoder, batch, n, enc)
        if kept is not None:
            kept[key] = state
    return state.steps(enc)
