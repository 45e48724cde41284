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
  (kept for the speed comparison; both give the same numbers).

Tokens have ``action_dim + 1`` entries: the action (one-hot when discrete) and a start flag.
"""

from __future__ import annotations

from typing import NamedTuple

import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_rpmat.common.agent_distributions import AgentActionHead, AgentDistribution
from sb3_rpmat.nn.attention import KVCache, MultiHeadAttention
from sb3_rpmat.nn.encoder import mlp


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

    def start(self, enc: th.Tensor) -> tuple[KVCache, KVCache, th.Tensor]:
        """Caches for incremental decoding plus the cross-attention queries of every position."""
        batch, n, _ = enc.shape
        attn = self.self_attn
        return (
            KVCache(batch, attn.n_head, n, attn.head_dim, enc),
            KVCache(batch, attn.n_head, n, attn.head_dim, enc),
            self.cross_attn.project_queries(enc),  # (batch, n_head, n, head_dim)
        )

    def step(self, x: th.Tensor, enc_k: th.Tensor, k: int, state: tuple[KVCache, KVCache, th.Tensor]) -> th.Tensor:
        """Position ``k`` only: ``x``, ``enc_k`` are ``(batch, 1, n_embd)``."""
        self_cache, cross_cache, cross_queries = state
        x = self.ln1(x + self.self_attn.step(self.self_attn.project_queries(x), x, self_cache))
        x = self.ln2(enc_k + self.cross_attn.step(cross_queries[:, :, k : k + 1], x, cross_cache))
        return self.ln3(x + self.mlp(x))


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

        :param mode: ``"cache"`` (incremental, keys/values kept) or ``"recompute"`` (MAT-style
            full-prefix pass at every position)
        """
        batch, n, _ = o_hat.shape
        enc = to_order(o_hat, order)
        mask_sorted = None if mask is None else to_order(mask, order)
        token = self.start_token(batch, o_hat)
        if mode == "cache":
            states = [block.start(enc) for block in self.blocks]
        elif mode == "recompute":
            tokens = o_hat.new_zeros(batch, n, self.action_dim + 1)
        else:
            raise ValueError(f"decode mode must be 'cache' or 'recompute', got {mode!r}")
        actions, log_probs = [], []
        for k in range(n):
            if mode == "cache":
                x = self.ln_in(self.token_embed(token)).unsqueeze(1)  # (batch, 1, n_embd)
                for block, state in zip(self.blocks, states):
                    x = block.step(x, enc[:, k : k + 1], k, state)
                feat = self.head(x[:, 0])
            else:
                tokens[:, k] = token
                feat = self.features(tokens[:, : k + 1], enc[:, : k + 1])[:, k]
            dist = self.distribution(feat, None if mask_sorted is None else mask_sorted[:, k])
            action = dist.get_actions(deterministic)
            actions.append(action)
            log_probs.append(dist.log_prob(action))
            token = self.action_token(action)
        return DecodeOutput(from_order(th.stack(actions, 1), order), from_order(th.stack(log_probs, 1), order))
