"""Incremental decoding of :class:`~sb3_rpmat.nn.decoder.OrderedDecoder`: one position at a time.

At rollout sizes (a few envs, n <= 32, n_embd 64) a decoding position costs the number of
tensor operations it dispatches (a few microseconds each on a CPU), not their arithmetic. So
each module hands over its weights refolded into an equivalent set that needs fewer operations
per position (its ``folded()`` method, next to its ``forward``:
:meth:`MultiHeadAttention.folded <sb3_rpmat.nn.attention.MultiHeadAttention.folded>`,
:meth:`MLP.folded <sb3_rpmat.nn.layers.MLP.folded>`, ...), and each attention layer keeps the
keys and values of earlier positions (:class:`~sb3_rpmat.nn.attention.AttentionCache`).
:meth:`DecoderBlock.incremental <sb3_rpmat.nn.decoder.DecoderBlock.incremental>` and
:meth:`OrderedDecoder.incremental <sb3_rpmat.nn.decoder.OrderedDecoder.incremental>` assemble
the classes below from those pieces (once per rollout, inside
:meth:`OrderedDecoder.fixed_weights <sb3_rpmat.nn.decoder.OrderedDecoder.fixed_weights>`;
otherwise at every ``generate`` call). On top of the attention folds:

* self-attention's query, key and folded-value projections are one matmul, cross-attention's
  key and folded value another; the cross-attention queries (from the encoder) are computed for
  all positions at once;
* every tensor of a position stays ``(batch, 1, ...)``, so no reshapes are dispatched;
* a discrete action's token embedding (Linear -> GELU -> LayerNorm of a one-hot) is a table
  lookup; the start token's is computed once;
* weights are held as plain tensors (``nn.Module`` attribute lookups cost a microsecond each).

The numbers equal the module pass (:meth:`OrderedDecoder.features`) up to float rounding
(``tests/test_rpmat.py`` compares them with the teacher-forced pass and with the MAT-style
recompute of :mod:`sb3_rpmat.nn.recompute`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch as th
import torch.nn.functional as F

from sb3_rpmat.nn.attention import FoldedAttention
from sb3_rpmat.nn.layers import FoldedGELULayer, FoldedMLP, NormArgs

#: ``step(k, previous_action) -> action-head output (batch, 1, A)`` of one decoding position; the
#: previous action is ``(batch, 1)`` (discrete) or ``(batch, 1, A)``, ``None`` at position 0
StepFn = Callable[[int, "th.Tensor | None"], th.Tensor]


class IncrementalBlock:
    """A decoder block (``x = ln1(x + self_attn(x)); x = ln2(enc + cross_attn(q=enc, kv=x));
    x = ln3(x + mlp(x))``) from its layers' folded weights, with its two key/value caches."""

    def __init__(
        self,
        self_attn: FoldedAttention,
        cross_attn: FoldedAttention,
        norms: tuple[NormArgs, NormArgs, NormArgs],
        mlp: FoldedMLP,
        batch: int,
        n: int,
        like: th.Tensor,
    ) -> None:
        (q_w, q_b), (kv_w, kv_b) = self_attn.query, self_attn.key_value
        self.sa = (th.cat([q_w, kv_w]), th.cat([q_b, kv_b]))
        self.sa_split = (q_w.shape[0], kv_w.shape[0])  # query, then keys and folded values
        self.ca, self.ca_query = cross_attn.key_value, cross_attn.query
        self.ln1, self.ln2, self.ln3 = norms
        self.mlp_in, self.gelu, self.mlp_out = mlp
        self.self_attn = self_attn.cache(batch, n, like)
        self.cross_attn = cross_attn.cache(batch, n, like)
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


class IncrementalDecoder:
    """An ordered decoder's folded weights and caches for one batch size and number of agents.

    :param blocks: the blocks' incremental forms
    :param embed: the token embedding (Linear without bias -> GELU) over ``action_dim + 1`` inputs
    :param embed_norm: the LayerNorm after it
    :param head: the feature head (Linear -> GELU -> LayerNorm)
    :param out: the action head's output layer (weight, bias)
    :param discrete: one-hot action tokens (tabulated) or continuous ones
    :param batch: rows per call
    """

    def __init__(
        self,
        blocks: Sequence[IncrementalBlock],
        embed: FoldedGELULayer,
        embed_norm: NormArgs,
        head: FoldedGELULayer,
        out: tuple[th.Tensor, th.Tensor],
        discrete: bool,
        batch: int,
    ) -> None:
        self.blocks = list(blocks)
        self.embed_gelu, self.ln_in = embed.approximate, embed_norm
        n_actions = embed.weight.shape[1] - 1  # the last input is the start flag
        # the start token [0, ..., 0, 1] picks the start flag's column
        self.start = self._embed(embed.weight[:, n_actions]).expand(batch, 1, -1).contiguous()
        # an action token's start flag is 0; a one-hot action picks one column: tabulate them all
        self.table = self._embed(embed.weight[:, :n_actions].t()) if discrete else None  # (A, n_embd)
        self.action_weight = None if discrete else embed.weight[:, :n_actions].contiguous()
        assert head.norm is not None
        self.head, self.head_gelu, self.head_norm = (head.weight, head.bias), head.approximate, head.norm
        self.out = out

    def _embed(self, pre: th.Tensor) -> th.Tensor:
        """Token features from the embedding's pre-activations: ``LN(GELU(.))``."""
        return F.layer_norm(F.gelu(pre, approximate=self.embed_gelu), *self.ln_in)

    def embed_action(self, action: th.Tensor) -> th.Tensor:
        if self.table is not None:
            return F.embedding(action, self.table)
        assert self.action_weight is not None
        return self._embed(F.linear(action, self.action_weight))

    def steps(self, enc: th.Tensor, who: th.Tensor | None = None) -> StepFn:
        """The step function for one ``generate`` call on ``enc`` ``(batch, n, n_embd)`` and the
        tokens' identity terms ``who`` (same shape, or ``None``), both in order positions."""
        for block in self.blocks:
            block.start(enc)
        enc_at = enc.transpose(0, 1).unsqueeze(2).contiguous().unbind(0)  # per position (batch, 1, n_embd)
        who_at = None if who is None else who.transpose(0, 1).unsqueeze(2).contiguous().unbind(0)
        blocks, start, embed_action = self.blocks, self.start, self.embed_action
        head, head_gelu, head_norm, out = self.head, self.head_gelu, self.head_norm, self.out

        def step(k: int, previous: th.Tensor | None) -> th.Tensor:
            x = start if previous is None else embed_action(previous)
            if who_at is not None and k:
                x = x + who_at[k]
            for block in blocks:
                x = block.step(k, x, enc_at[k])
            x = F.layer_norm(F.gelu(F.linear(x, *head), approximate=head_gelu), *head_norm)
            return F.linear(x, *out)

        return step
