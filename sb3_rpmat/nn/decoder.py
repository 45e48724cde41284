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
of tensor operations it dispatches, not their arithmetic. The cached mode
(:mod:`sb3_rpmat.nn.incremental`) refolds the weights so that a position needs few operations
(once per rollout inside :meth:`OrderedDecoder.fixed_weights`, else at every call), and
everything that does not depend on the sampled actions (cross-attention queries, the start
token's features, the log-probabilities) stays outside the per-position loop.

Tokens have ``action_dim + 1`` entries: the action (one-hot when discrete) and a start flag.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, NamedTuple, cast

import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_rpmat.common.agent_distributions import (
    MASKED_LOGIT,
    AgentActionHead,
    AgentDistribution,
    MaskedCategorical,
    MaskedDiagGaussian,
    sample_gumbel,
)
from sb3_rpmat.nn.attention import MultiHeadAttention
from sb3_rpmat.nn.encoder import mlp
from sb3_rpmat.nn.incremental import StepFn, incremental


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


def _linear(layer: nn.Linear, x: th.Tensor) -> th.Tensor:
    return F.linear(x, layer.weight, layer.bias)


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
        #: folded weights kept by :func:`~sb3_rpmat.nn.incremental.incremental` inside
        #: :meth:`fixed_weights` (``None`` outside)
        self.kept_incremental: dict[Any, Any] | None = None

    @contextmanager
    def fixed_weights(self) -> Iterator[None]:
        """Promise that the weights do not change inside the block (a rollout): cached decoding
        then refolds them once instead of at every :meth:`generate` call."""
        outer = self.kept_incremental
        self.kept_incremental = {} if outer is None else outer
        try:
            yield
        finally:
            self.kept_incremental = outer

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
        (the noise of all positions is drawn at once) and the log-probabilities (computed once
        for all positions, by the distribution class :meth:`evaluate` uses) are shared. A mask
        of all ones is dropped (it changes no number).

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
        step = self._cached_steps(enc) if mode == "cache" else self._recomputed_steps(enc)
        log_std = None if self.discrete else cast(th.Tensor, self.action_head.log_std)
        # The noise of every position is drawn at once and each position only adds its share:
        # discrete, Gumbel noise plus MASKED_LOGIT at unavailable actions (argmax of logits +
        # Gumbel is an exact categorical sample); continuous, std * N(0, 1) (times the dim mask).
        noise_at: tuple[th.Tensor | None, ...] = (None,) * n
        dim_mask_at: tuple[th.Tensor | None, ...] = (None,) * n
        if self.discrete:
            noise = None if deterministic else sample_gumbel(enc.new_empty(batch, n, self.action_dim))
            if mask_sorted is not None:
                blocked = th.where(mask_sorted > 0.5, 0.0, MASKED_LOGIT)
                noise = blocked if noise is None else noise + blocked
            if noise is not None:
                noise_at = noise.split(1, dim=1)  # (batch, 1, A) each
        else:
            assert log_std is not None
            if not deterministic:
                noise_at = (th.randn(batch, n, self.action_dim, dtype=enc.dtype, device=enc.device)
                            * log_std.exp()).split(1, dim=1)
            if mask_sorted is not None:
                dim_mask_at = mask_sorted.split(1, dim=1)
        actions: list[th.Tensor] = []
        outputs: list[th.Tensor] = []
        action = None
        for k in range(n):  # a position's tensors are (batch, 1, ...)
            out = step(k, action)  # (batch, 1, A): logits or Gaussian means
            noise_k = noise_at[k]
            action = out if noise_k is None else out + noise_k
            if self.discrete:
                action = action.argmax(-1)  # (batch, 1)
            else:
                dim_mask = dim_mask_at[k]
                if dim_mask is not None:
                    action = action * dim_mask
            actions.append(action)
            outputs.append(out)
        acts = th.cat(actions, 1)  # (batch, n) or (batch, n, A), order positions
        outs = th.cat(outputs, 1)  # (batch, n, A)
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
                tokens[:, k : k + 1] = self.action_token(previous)
            return _linear(out_layer, self.features(tokens[:, : k + 1], enc[:, : k + 1])[:, k : k + 1])

        return step

    def _cached_steps(self, enc: th.Tensor) -> StepFn:
        """Incremental decoding with refolded weights and per-layer key/value caches."""
        return incremental(self, enc)
