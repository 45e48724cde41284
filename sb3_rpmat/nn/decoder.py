"""MAT's autoregressive decoder run in a given agent order (Eq 12), with a key/value cache.

The agents are gathered into the order ``sigma``: position ``k`` holds agent ``sigma(k)``'s
observation representation, and its input token is the action of the agent at position
``k - 1`` (position 0 gets a start token). Each block applies causal self-attention over the
action tokens, causal attention whose query and residual are the encoder representations, and
an MLP. So the agent at position ``k`` sees the actions of its predecessors and nothing after.

* :meth:`OrderedDecoder.evaluate` scores stored actions in one teacher-forced pass, in the
  *stored* order (re-scoring in index order would break the PPO ratio, see REFERENCES).
* :meth:`OrderedDecoder.generate` samples actions one position at a time. With ``mode="cache"``
  each block keeps the keys/values of earlier positions, so the work per position is one token;
  ``mode="recompute"`` reruns the decoder on the whole prefix at each position, as MAT does
  (kept for the speed comparison; both give the same numbers up to float rounding).

Speed: at rollout sizes (a few envs, n <= 32, n_embd 64) a decoding position costs the number
of tensor operations it dispatches, not their arithmetic. The cached step therefore calls the
layers' weights through ``torch.nn.functional`` (no module dispatch), runs the self-attention
query/key/value projections as one matmul, stores a position's keys and values with one copy,
and leaves everything that does not depend on the sampled actions (cross-attention queries,
the start token's features, the log-probabilities) outside the per-position loop.

Tokens have ``action_dim + 1`` entries: the action (one-hot when discrete) and a start flag.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple, cast

import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_rpmat.common.agent_distributions import (
    AgentActionHead,
    AgentDistribution,
    MaskedCategorical,
    MaskedDiagGaussian,
)
from sb3_rpmat.nn.attention import KVCache, MultiHeadAttention
from sb3_rpmat.nn.encoder import mlp

#: ``step(k, previous_action) -> action-head output (batch, A)`` of one decoding position
StepFn = Callable[[int, th.Tensor | None], th.Tensor]


def to_order(x: th.Tensor, order: th.Tensor) -> th.Tensor:
    """Gather agent-indexed ``x`` ``(batch, n, ...)`` into order positions: ``out[:, k] = x[:, order[:, k]]``."""
    index = order.view(*order.shape, *([1] * (x.dim() - 2))).expand(*order.shape, *x.shape[2:])
    return x.gather(1, index)


def from_order(x: th.Tensor, order: th.Tensor) -> th.Tensor:
    """Inverse of :func:`to_order`: scatter position-indexed ``x`` back to agent indices."""
    index = order.view(*order.shape, *([1] * (x.dim() - 2))).expand(*order.shape, *x.shape[2:])
    return th.empty_like(x).scatter_(1, index, x)


class DecoderBlock(nn.Module):
    """``x = ln1(x + self_attn(x)); x = ln2(enc + attn(q=enc, kv=x)); x = ln3(x + mlp(x))``, causal."""

    def __init__(self, n_embd: int, n_head: int) -> None:
        super().__init__()
        self.self_attn = MultiHeadAttention(n_embd, n_embd, n_embd, n_head)
        self.ln1 = nn.LayerNorm(n_embd)
        self.cross_attn = MultiHeadAttention(n_embd, n_embd, n_embd, n_head)
        self.ln2 = nn.LayerNorm(n_embd)
        self.mlp = mlp(n_embd, n_embd, n_embd)
        self.ln3 = nn.LayerNorm(n_embd)

    def forward(self, x: th.Tensor, enc: th.Tensor) -> th.Tensor:
        """:param x: ``(batch, L, n_embd)`` token features; :param enc: ``(batch, L, n_embd)``."""
        x = self.ln1(x + self.self_attn(x, x, causal=True))
        x = self.ln2(enc + self.cross_attn(enc, x, causal=True))
        return self.ln3(x + self.mlp(x))

    def start(self, enc: th.Tensor) -> BlockState:
        """What :meth:`step` needs, built once per :meth:`OrderedDecoder.generate` call.

        :param enc: ``(batch, n, n_embd)`` encoder representations in order positions
        """
        batch, n, _ = enc.shape
        sa = self.self_attn
        weight, bias = sa.fused_self_weights()
        return BlockState(
            KVCache(batch, sa.n_head, n, sa.head_dim, enc),
            KVCache(batch, sa.n_head, n, sa.head_dim, enc),
            self.cross_attn.project_queries(enc).split(1, dim=2),  # n x (batch, n_head, 1, head_dim)
            weight,
            bias,
        )

    def step(self, x: th.Tensor, enc_k: th.Tensor, k: int, state: BlockState) -> th.Tensor:
        """:meth:`forward` at position ``k`` only: ``x`` and ``enc_k`` are ``(batch, n_embd)``."""
        batch, n_embd = x.shape
        sa, ca = self.self_attn, self.cross_attn
        q, kv = F.linear(x, state.self_weight, state.self_bias).split((n_embd, 2 * n_embd), dim=1)
        x = _layer_norm(self.ln1, x + sa.step(q.view(batch, sa.n_head, 1, sa.head_dim), kv, state.self_cache))
        kv = F.linear(x, ca.key_value.weight, ca.key_value.bias)  # (batch, 2 * n_embd)
        x = _layer_norm(self.ln2, enc_k + ca.step(state.cross_queries[k], kv, state.cross_cache))
        return _layer_norm(self.ln3, x + _mlp(self.mlp, x))


class BlockState(NamedTuple):
    """What one :class:`DecoderBlock` keeps between decoding positions."""

    self_cache: KVCache
    cross_cache: KVCache
    cross_queries: tuple[th.Tensor, ...]  # per position (batch, n_head, 1, head_dim)
    self_weight: th.Tensor  # (3 * n_embd, n_embd): query and key/value weights stacked
    self_bias: th.Tensor  # (3 * n_embd,)


def _layer_norm(ln: nn.LayerNorm, x: th.Tensor) -> th.Tensor:
    return F.layer_norm(x, ln.normalized_shape, ln.weight, ln.bias, ln.eps)


def _gelu(act: nn.GELU, x: th.Tensor) -> th.Tensor:
    return F.gelu(x, approximate=act.approximate)


def _linear(layer: nn.Linear, x: th.Tensor) -> th.Tensor:
    return F.linear(x, layer.weight, layer.bias)


def _mlp(mlp: nn.Sequential, x: th.Tensor) -> th.Tensor:
    """``Linear -> GELU -> Linear`` of :func:`~sb3_rpmat.nn.encoder.mlp`, without module dispatch."""
    first, act, second = cast(nn.Linear, mlp[0]), cast(nn.GELU, mlp[1]), cast(nn.Linear, mlp[2])
    return _linear(second, _gelu(act, _linear(first, x)))


class DecodeOutput(NamedTuple):
    actions: th.Tensor  # (batch, n) long or (batch, n, A), agent-indexed
    log_prob: th.Tensor  # (batch, n) agent-indexed


class OrderedDecoder(nn.Module):
    """Autoregressive action decoder over an arbitrary agent order.

    :param action_dim: discrete action count, or (padded) continuous action size
    :param discrete: categorical or Gaussian actions
    :param n_embd: model width
    :param n_head: attention heads
    :param n_block: decoder blocks
    :param log_std_init: initial log-std of the Gaussian
    """

    def __init__(
        self,
        action_dim: int,
        discrete: bool,
        n_embd: int = 64,
        n_head: int = 1,
        n_block: int = 1,
        log_std_init: float = -1.0,
    ) -> None:
        super().__init__()
        self.action_dim = action_dim
        self.discrete = discrete
        self.token_embed = nn.Sequential(nn.Linear(action_dim + 1, n_embd, bias=False), nn.GELU())
        self.ln_in = nn.LayerNorm(n_embd)
        self.blocks = nn.ModuleList(DecoderBlock(n_embd, n_head) for _ in range(n_block))
        self.head = nn.Sequential(nn.Linear(n_embd, n_embd), nn.GELU(), nn.LayerNorm(n_embd))
        self.action_head = AgentActionHead(n_embd, action_dim, discrete, log_std_init)

    # tokens ------------------------------------------------------------------------------------
    def start_token(self, batch: int, like: th.Tensor) -> th.Tensor:
        token = like.new_zeros(batch, self.action_dim + 1)
        token[:, -1] = 1.0
        return token

    def action_token(self, action: th.Tensor) -> th.Tensor:
        """:param action: ``(...)`` long or ``(..., A)`` float -> ``(..., A + 1)`` token."""
        if self.discrete:
            encoded = F.one_hot(action.long(), self.action_dim).float()
        else:
            encoded = action
        return F.pad(encoded, (0, 1))

    def shifted_tokens(self, actions_in_order: th.Tensor) -> th.Tensor:
        """Teacher-forcing input: start token, then the actions of positions ``0..n-2``."""
        tokens = self.action_token(actions_in_order[:, :-1])
        start = self.start_token(tokens.shape[0], tokens).unsqueeze(1)
        return th.cat([start, tokens], dim=1)  # (batch, n, A + 1)

    # passes ------------------------------------------------------------------------------------
    def features(self, tokens: th.Tensor, enc: th.Tensor) -> th.Tensor:
        """Full causal pass. :param tokens: ``(batch, L, A+1)``; :param enc: ``(batch, L, n_embd)``."""
        x = self.ln_in(self.token_embed(tokens))
        for block in self.blocks:
            x = block(x, enc)
        return self.head(x)

    def distribution(self, features: th.Tensor, mask: th.Tensor | None) -> AgentDistribution:
        return self.action_head(features, mask)

    def evaluate(
        self, o_hat: th.Tensor, order: th.Tensor, actions: th.Tensor, mask: th.Tensor | None
    ) -> tuple[th.Tensor, th.Tensor]:
        """Teacher-forced log-probs and entropies of stored actions, in the stored order.

        :param o_hat: ``(batch, n, n_embd)`` agent-indexed
        :param order: ``(batch, n)``
        :param actions: ``(batch, n)`` or ``(batch, n, A)`` agent-indexed
        :param mask: ``(batch, n, A)`` agent-indexed action mask
        :return: log-probs and entropies ``(batch, n)``, agent-indexed
        """
        acts = to_order(actions, order)
        feats = self.features(self.shifted_tokens(acts), to_order(o_hat, order))
        dist = self.distribution(feats, None if mask is None else to_order(mask, order))
        return from_order(dist.log_prob(acts), order), from_order(dist.entropy(), order)

    @th.no_grad()
    def generate(
        self,
        o_hat: th.Tensor,
        order: th.Tensor,
        mask: th.Tensor | None,
        deterministic: bool = False,
        mode: str = "cache",
    ) -> DecodeOutput:
        """Sample actions position by position in ``order``.

        The two modes differ only in how a position's action-head output is computed; sampling
        and the log-probabilities (computed once for all positions, by the distribution class
        :meth:`evaluate` uses) are shared. A mask of all ones is dropped (it changes no number).

        :param o_hat: ``(batch, n, n_embd)`` agent-indexed
        :param order: ``(batch, n)``: ``order[:, k]`` is the agent acting at position ``k``
        :param mask: ``(batch, n, A)`` agent-indexed action mask, or ``None``
        :param deterministic: mode of each conditional instead of a sample
        :param mode: ``"cache"`` (incremental, keys/values kept) or ``"recompute"`` (MAT-style
            full-prefix pass at every position)
        """
        if mode not in ("cache", "recompute"):
            raise ValueError(f"decode mode must be 'cache' or 'recompute', got {mode!r}")
        batch, n, _ = o_hat.shape
        enc = to_order(o_hat, order)  # (batch, n, n_embd) in order positions
        if mask is not None and bool((mask == 1).all()):
            mask = None
        mask_sorted = None if mask is None else to_order(mask, order)
        mask_at = (None,) * n if mask_sorted is None else mask_sorted.unbind(1)
        step = self._cached_steps(enc) if mode == "cache" else self._recomputed_steps(enc)
        log_std = None if self.discrete else cast(th.Tensor, self.action_head.log_std)
        std = None if log_std is None else log_std.exp().expand(batch, self.action_dim)  # as MaskedDiagGaussian.sample
        actions: list[th.Tensor] = []
        outputs: list[th.Tensor] = []
        action = None
        for k in range(n):
            out = step(k, action)  # (batch, A): logits or Gaussian means
            mask_k = mask_at[k]
            if std is None:
                action = MaskedCategorical(out, mask_k).get_actions(deterministic)  # (batch,)
            else:  # MaskedDiagGaussian.get_actions: th.normal draws the same numbers as mean + randn * std
                action = out if deterministic else th.normal(out, std)
                if mask_k is not None:
                    action = action * mask_k
            actions.append(action)
            outputs.append(out)
        acts = th.stack(actions, 1)  # (batch, n) or (batch, n, A), order positions
        outs = th.stack(outputs, 1)  # (batch, n, A)
        dist: AgentDistribution = (
            MaskedCategorical(outs, mask_sorted) if log_std is None else MaskedDiagGaussian(outs, log_std, mask_sorted)
        )
        return DecodeOutput(from_order(acts, order), from_order(dist.log_prob(acts), order))

    def _recomputed_steps(self, enc: th.Tensor) -> StepFn:
        """MAT-style: the full decoder on the whole prefix ``0..k``, keeping position ``k``."""
        batch, n, _ = enc.shape
        tokens = enc.new_zeros(batch, n, self.action_dim + 1)
        tokens[:, 0] = self.start_token(batch, enc)
        out_layer = cast(nn.Linear, self.action_head.net)

        def step(k: int, previous: th.Tensor | None) -> th.Tensor:
            if previous is not None:
                tokens[:, k] = self.action_token(previous)
            return _linear(out_layer, self.features(tokens[:, : k + 1], enc[:, : k + 1])[:, k])

        return step

    def _cached_steps(self, enc: th.Tensor) -> StepFn:
        """Incremental decoding: each block's keys/values of earlier positions are kept."""
        batch = enc.shape[0]
        blocks = [cast(DecoderBlock, block) for block in self.blocks]
        states = [block.start(enc) for block in blocks]
        enc_at = enc.unbind(1)  # per position (batch, n_embd)
        start = self.ln_in(self.token_embed(self.start_token(batch, enc)))  # (batch, n_embd)
        embed, act = cast(nn.Linear, self.token_embed[0]), cast(nn.GELU, self.token_embed[1])
        head, head_act = cast(nn.Linear, self.head[0]), cast(nn.GELU, self.head[1])
        head_norm = cast(nn.LayerNorm, self.head[2])
        out_layer = cast(nn.Linear, self.action_head.net)
        # An action token is [action, 0]: its start flag contributes nothing, and a one-hot
        # action picks one column of the weight, so both are a smaller op with the same numbers.
        if self.discrete:
            table = embed.weight[:, : self.action_dim].t().contiguous()  # (A, n_embd)

            def embed_action(action: th.Tensor) -> th.Tensor:
                return F.embedding(action, table)
        else:
            weight = embed.weight[:, : self.action_dim].contiguous()  # (n_embd, A)

            def embed_action(action: th.Tensor) -> th.Tensor:
                return F.linear(action, weight)

        def step(k: int, previous: th.Tensor | None) -> th.Tensor:
            x = start if previous is None else _layer_norm(self.ln_in, _gelu(act, embed_action(previous)))
            for block, state in zip(blocks, states):
                x = block.step(x, enc_at[k], k, state)
            return _linear(out_layer, _layer_norm(head_norm, _gelu(head_act, _linear(head, x))))

        return step
