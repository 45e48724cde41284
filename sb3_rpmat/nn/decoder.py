"""MAT's autoregressive decoder run in a given agent order (Eq 12), with a key/value cache.

The agents are gathered into the order ``sigma``: position ``k`` holds agent ``sigma(k)``'s
observation representation, and its input token is the action of the agent at position
``k - 1`` (position 0 gets a start token). Each block applies causal self-attention over the
action tokens, causal attention whose query and residual are the encoder representations, and
an MLP. So the agent at position ``k`` sees the actions of its predecessors and nothing after.

* :meth:`OrderedDecoder.evaluate` scores stored actions in one teacher-forced pass, in the
  *stored* order (re-scoring in index order would break the PPO ratio: docs/algorithm.md).
* :meth:`OrderedDecoder.generate` samples actions one position at a time with a key/value
  cache: each block keeps the keys/values of earlier positions, so the work per position is one
  token. (MAT instead reruns the decoder on the whole prefix at each position;
  :mod:`sb3_rpmat.nn.recompute` keeps that way, for the speed comparison and the tests: both
  give the same numbers up to float rounding.)

Speed: at rollout sizes (a few envs, n <= 32, n_embd 64) a decoding position costs the number of
tensor operations it dispatches, not their arithmetic. Each module refolds its own weights into
an equivalent set that needs few operations per position (its ``folded()`` / ``incremental()``
method; assembled in :mod:`sb3_rpmat.nn.incremental`, once per rollout inside
:meth:`OrderedDecoder.fixed_weights`, else at every call), and everything that does not depend
on the sampled actions (cross-attention queries, the start token's features, the sampling noise,
the log-probabilities) stays outside the per-position loop.

Tokens have ``action_dim + 1`` entries: the action (one-hot when discrete) and a start flag.
That token says *which* actions came before, not *whose*: in a fixed order the position stands in
for the agent, in a learned or random order nothing does, and two joint actions that swap the
predecessors' actions and their places give the next agent the same input. With ``who_dim > 0``
the token at position ``k`` also carries the identity of the agent that took the action, a
bias-free linear map of that agent's features (``ident``: the policy passes ``o_hat``, and the
role vector ``g`` for RPMAT) added to the token's embedding::

    x_0 = LN(GELU(W [0, 1]))
    x_k = LN(GELU(W [a_sigma(k-1), 0])) + P ident_sigma(k-1)        k >= 1

The identities are known before the first position, so cached decoding adds one precomputed
row per position.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, NamedTuple, cast

import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_rpmat.common.action_distributions import AgentActionHead, AgentDistribution
from sb3_rpmat.nn.attention import MultiHeadAttention
from sb3_rpmat.nn.incremental import IncrementalBlock, IncrementalDecoder, StepFn
from sb3_rpmat.nn.layers import GELULayer, layer_norm_args, mlp

#: ``steps(enc, who) -> step``: how :meth:`OrderedDecoder.generate` computes each position's output
#: from the encoder representations ``enc`` ``(batch, n, n_embd)`` and the identity terms ``who``
#: (``(batch, n, n_embd)`` or ``None``, :meth:`OrderedDecoder.who_terms`), both in order positions
StepsFactory = Callable[[th.Tensor, "th.Tensor | None"], StepFn]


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

    def incremental(self, batch: int, n: int, like: th.Tensor) -> IncrementalBlock:
        """This block with folded weights and key/value caches for ``n`` positions of ``batch`` rows."""
        norms = (layer_norm_args(self.ln1), layer_norm_args(self.ln2), layer_norm_args(self.ln3))
        return IncrementalBlock(self.self_attn.folded(), self.cross_attn.folded(), norms, self.mlp.folded(),
                                batch, n, like)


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
    :param std_bound: bound the Gaussian's std in ``(0, std_bound)`` (MAT: 0.5), ``None``: free log-std
    :param who_dim: size of the per-agent identity features a token carries (module docstring);
        0: MAT's action-only tokens
    """

    def __init__(
        self,
        action_dim: int,
        discrete: bool,
        n_embd: int = 64,
        n_head: int = 1,
        n_block: int = 1,
        log_std_init: float = -1.0,
        std_bound: float | None = None,
        who_dim: int = 0,
    ) -> None:
        super().__init__()
        if who_dim < 0:
            raise ValueError(f"who_dim must be >= 0, got {who_dim}")
        self.action_dim = action_dim
        self.discrete = discrete
        self.who_dim = who_dim
        self.token_embed = GELULayer(action_dim + 1, n_embd, bias=False)
        #: ``P``: the acting agent's identity features -> a term of its action's token (``None``: action-only tokens)
        self.who_embed = nn.Linear(who_dim, n_embd, bias=False) if who_dim else None
        self.ln_in = nn.LayerNorm(n_embd)
        self.blocks = nn.ModuleList(DecoderBlock(n_embd, n_head) for _ in range(n_block))
        self.head = GELULayer(n_embd, n_embd, norm=True)
        self.action_head = AgentActionHead(n_embd, action_dim, discrete, log_std_init, std_bound)
        #: folded weights and caches kept by :meth:`cached_steps` inside :meth:`fixed_weights`
        #: (``None`` outside)
        self.kept_incremental: dict[Any, IncrementalDecoder] | None = None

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
        if self.discrete:  # the one-hot written straight into the padded token (no range check, no pad)
            token = th.zeros(*action.shape, self.action_dim + 1, device=action.device)
            return token.scatter_(-1, action.long().unsqueeze(-1), 1.0)
        return F.pad(action, (0, 1))

    def shifted_tokens(self, actions_in_order: th.Tensor) -> th.Tensor:
        """Teacher-forcing input: start token, then the actions of positions ``0..n-2``."""
        if self.discrete:  # the start flag is the token's last slot, "action" ``action_dim``: one scatter
            previous = actions_in_order[:, :-1].long()
            start = previous.new_full((previous.shape[0], 1), self.action_dim)
            return self.action_token(th.cat([start, previous], dim=1))
        tokens = self.action_token(actions_in_order[:, :-1])
        start = self.start_token(tokens.shape[0], tokens).unsqueeze(1)
        return th.cat([start, tokens], dim=1)  # (batch, n, A + 1)

    def who_terms(self, ident: th.Tensor | None) -> th.Tensor | None:
        """The identity term of each position's token: ``P ident[:, k - 1]``, zero at position 0.

        :param ident: ``(batch, n, who_dim)`` identity features in order positions (``None`` or a
            decoder without identities: ``None``)
        :return: ``(batch, n, n_embd)`` or ``None``
        """
        if self.who_embed is None or ident is None:
            return None
        if ident.shape[-1] != self.who_dim:
            raise ValueError(f"identity features have size {ident.shape[-1]}, the decoder takes {self.who_dim}")
        return F.pad(self.who_embed(ident[:, :-1]), (0, 0, 1, 0))  # (batch, n, n_embd)

    def _ordered(
        self, o_hat: th.Tensor, order: th.Tensor, ident: th.Tensor | None, ident_has_enc: bool,
    ) -> tuple[th.Tensor, th.Tensor | None]:
        """``o_hat`` and the identity terms in order positions, with one gather where ``ident`` holds ``o_hat``."""
        if ident is None or self.who_embed is None:
            return to_order(o_hat, order), None
        ordered = to_order(ident, order)
        enc = ordered[..., : o_hat.shape[-1]] if ident_has_enc else to_order(o_hat, order)
        return enc, self.who_terms(ordered)

    # passes ------------------------------------------------------------------------------------
    def features(self, tokens: th.Tensor, enc: th.Tensor, who: th.Tensor | None = None) -> th.Tensor:
        """Full causal pass. :param tokens: ``(batch, L, A+1)``; :param enc: ``(batch, L, n_embd)``;
        :param who: ``(batch, L, n_embd)`` identity terms (:meth:`who_terms`) or ``None``."""
        x = self.ln_in(self.token_embed(tokens))
        if who is not None:
            x = x + who
        for block in self.blocks:
            x = block(x, enc)
        return self.head(x)

    def distribution(self, features: th.Tensor, mask: th.Tensor | None) -> AgentDistribution:
        return self.action_head(features, mask)

    def evaluate(
        self, o_hat: th.Tensor, order: th.Tensor, actions: th.Tensor, mask: th.Tensor | None,
        ident: th.Tensor | None = None,
        ident_has_enc: bool = False,
    ) -> tuple[th.Tensor, th.Tensor]:
        """Teacher-forced log-probs and entropies of stored actions, in the stored order.

        :param o_hat: ``(batch, n, n_embd)`` agent-indexed
        :param order: ``(batch, n)``
        :param actions: ``(batch, n)`` or ``(batch, n, A)`` agent-indexed
        :param mask: ``(batch, n, A)`` agent-indexed action mask
        :param ident: ``(batch, n, who_dim)`` agent-indexed identity features (``who_dim > 0``)
        :param ident_has_enc: ``ident[..., :n_embd]`` is ``o_hat`` itself (gathered once for both)
        :return: log-probs and entropies ``(batch, n)``, agent-indexed
        """
        acts = to_order(actions, order)
        enc, who = self._ordered(o_hat, order, ident, ident_has_enc)
        feats = self.features(self.shifted_tokens(acts), enc, who)
        dist = self.distribution(feats, None if mask is None else to_order(mask, order))
        return from_order(dist.log_prob(acts), order), from_order(dist.entropy(), order)

    @th.no_grad()
    def generate(
        self,
        o_hat: th.Tensor,
        order: th.Tensor,
        mask: th.Tensor | None,
        deterministic: bool = False,
        steps: StepsFactory | None = None,
        ident: th.Tensor | None = None,
        ident_has_enc: bool = False,
    ) -> DecodeOutput:
        """Sample actions position by position in ``order``.

        The noise of every position is drawn at once (:meth:`AgentActionHead.predrawn
        <sb3_rpmat.common.action_distributions.AgentActionHead.predrawn>`) and the
        log-probabilities are computed once for all positions, by the distribution class
        :meth:`evaluate` uses. A mask of all ones is dropped (it changes no number).

        :param o_hat: ``(batch, n, n_embd)`` agent-indexed
        :param order: ``(batch, n)``: ``order[:, k]`` is the agent acting at position ``k``
        :param mask: ``(batch, n, A)`` agent-indexed action mask, or ``None``
        :param deterministic: mode of each conditional instead of a sample
        :param steps: how a position's action-head output is computed (``steps(enc) -> step``);
            ``None``: the cached decoding, :meth:`cached_steps`. (:mod:`sb3_rpmat.nn.recompute`
            holds MAT's full-prefix recompute for this.)
        :param ident: ``(batch, n, who_dim)`` agent-indexed identity features (``who_dim > 0``)
        :param ident_has_enc: ``ident[..., :n_embd]`` is ``o_hat`` itself (gathered once for both)
        """
        batch, n, _ = o_hat.shape
        enc, who = self._ordered(o_hat, order, ident, ident_has_enc)  # (batch, n, n_embd) in order positions
        if mask is not None and bool((mask == 1).all()):
            mask = None
        mask_sorted = None if mask is None else to_order(mask, order)
        step = (self.cached_steps if steps is None else steps)(enc, who)
        sampler = self.action_head.predrawn((batch, n, self.action_dim), mask_sorted, deterministic, enc)
        sample = sampler.sample
        actions: list[th.Tensor] = []
        outputs: list[th.Tensor] = []
        action = None
        for k in range(n):  # a position's tensors are (batch, 1, ...)
            out = step(k, action)  # (batch, 1, A): logits or Gaussian means
            action = sample(k, out)  # (batch, 1) long or (batch, 1, A)
            actions.append(action)
            outputs.append(out)
        acts = th.cat(actions, 1)  # (batch, n) or (batch, n, A), order positions
        dist = sampler.distribution(th.cat(outputs, 1))
        return DecodeOutput(from_order(acts, order), from_order(dist.log_prob(acts), order))

    # incremental decoding ----------------------------------------------------------------------
    def incremental(self, batch: int, n: int, like: th.Tensor) -> IncrementalDecoder:
        """The decoder with folded weights and key/value caches for ``n`` positions of ``batch`` rows
        (dtype and device of ``like``); see :mod:`sb3_rpmat.nn.incremental`."""
        return IncrementalDecoder(
            [cast(DecoderBlock, block).incremental(batch, n, like) for block in self.blocks],
            self.token_embed.folded(), layer_norm_args(self.ln_in), self.head.folded(),
            self.action_head.folded(), self.discrete, batch,
        )

    def cached_steps(self, enc: th.Tensor, who: th.Tensor | None = None) -> StepFn:
        """The step function of cached decoding on ``enc`` ``(batch, n, n_embd)`` and the identity
        terms ``who`` (:meth:`who_terms`; order positions).

        The weights are refolded at every call, except inside :meth:`fixed_weights` (a rollout),
        where the folded weights and caches of the first call are reused by the calls with the
        same batch size and number of agents. (Parameter version counters cannot tell when to
        refold: fused optimizers do not bump them.)
        """
        batch, n, _ = enc.shape
        key = (batch, n, enc.dtype, enc.device)  # what the caches depend on besides the weights
        kept = self.kept_incremental
        state = None if kept is None else kept.get(key)
        if state is None:
            state = self.incremental(batch, n, enc)
            if kept is not None:
                kept[key] = state
        return state.steps(enc, who)
