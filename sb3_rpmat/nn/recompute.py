"""MAT-style action generation: the whole decoder rerun on the prefix at every position.

The official MAT has no key/value cache: for each agent it runs the full decoder over all
positions decoded so far and keeps the last one, so generation work grows with n². This module
keeps that way as the reference that cached decoding is checked against (``tests/test_rpmat.py``)
and as the baseline of ``benchmarks/generation.py``; the policy decodes with the cache only, and
both give the same numbers up to float rounding:

* :func:`recomputed_steps` is a step function for :meth:`OrderedDecoder.generate
  <sb3_rpmat.nn.decoder.OrderedDecoder.generate>` (its ``steps`` argument), built from the
  decoder's teacher-forced pass :meth:`~sb3_rpmat.nn.decoder.OrderedDecoder.features`;
* :func:`generate_recomputed` is ``generate`` with it (same sampling and log-probabilities);
* :func:`recomputing` makes a policy's ``act`` decode this way inside a ``with`` block.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from functools import partial

import torch as th

from sb3_rpmat.nn.decoder import DecodeOutput, OrderedDecoder
from sb3_rpmat.nn.incremental import StepFn


def recomputed_steps(decoder: OrderedDecoder, enc: th.Tensor, who: th.Tensor | None = None) -> StepFn:
    """MAT-style: the full decoder on the whole prefix ``0..k``, keeping position ``k``.

    :param enc: ``(batch, n, n_embd)`` encoder representations in order positions
    :param who: ``(batch, n, n_embd)`` the tokens' identity terms in order positions, or ``None``
    """
    batch, n, _ = enc.shape
    tokens = enc.new_zeros(batch, n, decoder.action_dim + 1)
    tokens[:, 0] = decoder.start_token(batch, enc)

    def step(k: int, previous: th.Tensor | None) -> th.Tensor:
        if previous is not None:
            tokens[:, k : k + 1] = decoder.action_token(previous)
        prefix_who = None if who is None else who[:, : k + 1]
        features = decoder.features(tokens[:, : k + 1], enc[:, : k + 1], prefix_who)[:, k : k + 1]
        return decoder.action_head.outputs(features)

    return step


def generate_recomputed(
    decoder: OrderedDecoder,
    o_hat: th.Tensor,
    order: th.Tensor,
    mask: th.Tensor | None,
    deterministic: bool = False,
    ident: th.Tensor | None = None,
    ident_has_enc: bool = False,
) -> DecodeOutput:
    """:meth:`OrderedDecoder.generate` with the full-prefix recompute instead of the cache."""
    return OrderedDecoder.generate(decoder, o_hat, order, mask, deterministic,
                                   steps=partial(recomputed_steps, decoder), ident=ident, ident_has_enc=ident_has_enc)


@contextmanager
def recomputing(decoder: OrderedDecoder) -> Iterator[None]:
    """Inside the block, ``decoder.generate`` (what ``RPMATPolicy.act`` calls) recomputes the prefix."""
    decoder.generate = partial(generate_recomputed, decoder)  # type: ignore[method-assign]
    try:
        yield
    finally:
        del decoder.generate
