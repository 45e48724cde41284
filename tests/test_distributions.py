"""Plackett-Luce over agent orders (Eq 11): normalisation, sampling, mode, entropy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch as th
from scipy import stats

from sb3_rpmat.nn.rgca import order_logits, priority_scores
from sb3_rpmat.plackett_luce import PlackettLuce, _all_permutations


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_probabilities_sum_to_one(n):
    th.manual_seed(n)
    dist = PlackettLuce(th.randn(4, n) * 3)
    perms = _all_permutations(n).unsqueeze(0).expand(4, -1, -1)
    total = dist.log_prob(perms).exp().sum(-1)
    assert th.allclose(total, th.ones(4), atol=1e-5)


def test_log_prob_matches_product_formula():
    logits = th.tensor([[0.3, -1.2, 2.0, 0.5]])
    order = th.tensor([[2, 0, 3, 1]])
    expected = 0.0
    remaining = [0, 1, 2, 3]
    for item in order[0].tolist():
        weights = th.exp(logits[0, remaining])
        expected += math.log(float(th.exp(logits[0, item]) / weights.sum()))
        remaining.remove(item)
    assert PlackettLuce(logits).log_prob(order).item() == pytest.approx(expected, abs=1e-5)


def test_log_prob_is_stable_for_large_logits():
    dist = PlackettLuce(th.tensor([[1000.0, -1000.0, 0.0]]))
    lp = dist.log_prob(th.tensor([[0, 2, 1], [1, 2, 0]]).unsqueeze(0))
    assert th.isfinite(lp[0, 0]) and lp[0, 0].item() == pytest.approx(0.0, abs=1e-4)
    assert lp[0, 1].item() < -1000  # finite-or--inf, never NaN
    assert not th.isnan(lp).any()


def test_sample_frequencies_match_log_prob():
    th.manual_seed(0)
    n, draws = 4, 40_000
    logits = th.tensor([1.5, 0.0, -0.5, 0.7])
    dist = PlackettLuce(logits.expand(draws, n))
    samples = dist.sample()
    perms = _all_permutations(n)
    codes = (samples * th.tensor([n**3, n**2, n, 1])).sum(-1)
    perm_codes = (perms * th.tensor([n**3, n**2, n, 1])).sum(-1)
    observed = np.array([(codes == c).sum().item() for c in perm_codes])
    expected = PlackettLuce(logits[None]).log_prob(perms[None]).exp()[0].numpy() * draws
    assert observed.sum() == draws  # every sample is a permutation
    _, p_value = stats.chisquare(observed, expected)
    assert p_value > 1e-3


def test_mode_is_most_probable_permutation():
    th.manual_seed(1)
    for _ in range(10):
        logits = th.randn(1, 5) * 2
        dist = PlackettLuce(logits)
        perms = _all_permutations(5)
        probs = dist.log_prob(perms[None])[0]
        assert th.equal(dist.mode()[0], perms[probs.argmax()])


def test_chain_entropy_is_unbiased_estimate_of_exact():
    th.manual_seed(2)
    logits = th.randn(3, 5) * 1.5
    dist = PlackettLuce(logits)
    exact = dist.exact_entropy()
    big = PlackettLuce(logits.repeat_interleave(4000, 0))
    estimate = big.chain_entropy(big.sample()).view(3, 4000).mean(-1)
    assert th.allclose(estimate, exact, atol=0.03)
    uniform = PlackettLuce(th.zeros(1, 5)).exact_entropy()
    assert uniform.item() == pytest.approx(math.log(120), abs=1e-4)


def test_entropy_gradient_is_finite():
    logits = th.randn(2, 8, requires_grad=True)
    dist = PlackettLuce(logits)
    dist.entropy(dist.sample()).sum().backward()  # n > 5: chain-rule estimate
    assert th.isfinite(logits.grad).all()


# ---------------------------------------------------------------------- score forms (Eq 10-11)
def _first_prob(raw: th.Tensor, form: str, scale: float = 1.0) -> float:
    """Probability that agent 0 is placed first, for raw scorer outputs ``(1, n)``."""
    logits = order_logits(priority_scores(raw, form), form, scale)
    return float(th.softmax(logits, -1)[0, 0])


def test_only_an_unbounded_form_puts_one_of_eight_agents_first_with_probability_090():
    """The paper's sigmoid scores cap the best of 8 agents' first-place probability at e / (e + 7)
    (about 0.28) and PMAT's at 10 / 17, whatever the scorer outputs; raw logits reach 0.9."""
    extreme = th.tensor([[30.0] + [-30.0] * 7])
    assert _first_prob(extreme, "paper") <= math.e / (math.e + 7) + 1e-6 < 0.3
    assert _first_prob(extreme, "pmat") <= 10 / 17 + 1e-6
    assert _first_prob(th.tensor([[5.0] + [0.0] * 7]), "logit") >= 0.9
    assert _first_prob(extreme, "paper", scale=10.0) >= 0.9  # a temperature sharpens the paper's form too


@pytest.mark.parametrize("n", [2, 3, 4])
def test_pmat_form_gives_order_probabilities_proportional_to_the_scores(n):
    """P(sigma) = prod_k S_sigma(k) / sum_{m >= k} S_sigma(m) with S = 9 sigmoid(x) + 1, checked
    against every permutation by hand."""
    th.manual_seed(n)
    raw = th.randn(2, n, dtype=th.float64) * 2
    scores = priority_scores(raw, "pmat")
    assert bool(((scores >= 1) & (scores <= 10)).all())
    dist = PlackettLuce(order_logits(scores, "pmat", 1.0))
    perms = _all_permutations(n)
    got = dist.log_prob(perms.unsqueeze(0).expand(2, -1, -1)).exp()
    for row in range(2):
        s = scores[row].tolist()
        for p, perm in enumerate(perms.tolist()):
            expected, left = 1.0, list(perm)
            for item in perm:
                expected *= s[item] / sum(s[j] for j in left)
                left.remove(item)
            assert float(got[row, p]) == pytest.approx(expected, rel=1e-9)
    assert float(got.sum(-1).min()) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("places", [1, 2, 3])
def test_top_k_log_prob_is_the_marginal_of_the_first_places(places):
    """``log_prob(order, k)`` is the probability of the first k places, every completion summed."""
    th.manual_seed(places)
    n = 4
    logits = th.randn(1, n) * 2
    dist = PlackettLuce(logits)
    perms = _all_permutations(n)
    full = dist.log_prob(perms[None])[0].exp()  # (n!,)
    head = dist.log_prob(perms[None], places)[0].exp()
    for index, perm in enumerate(perms):
        same_head = (perms[:, :places] == perm[:places]).all(-1)
        assert head[index].item() == pytest.approx(full[same_head].sum().item(), abs=1e-6)
    # and it is not the whole order's unless the later places are forced
    assert places == n - 1 or not th.allclose(head, full)


def test_top_k_log_prob_counts_only_living_places():
    logits = th.tensor([[0.5, 2.0, -1.0, 0.3]])
    valid = th.tensor([[True, False, True, False]])
    order = th.tensor([[2, 0, 1, 3]])  # the two living, then the dead in index order
    dist = PlackettLuce(logits, valid)
    # two living agents: the first place decides the order, so top-1 is the whole probability
    assert dist.log_prob(order, 1).item() == pytest.approx(dist.log_prob(order).item(), abs=1e-6)
    expected = -math.log1p(math.exp(0.5 - (-1.0)))  # agent 2 first among {0, 2}
    assert dist.log_prob(order, 3).item() == pytest.approx(expected, abs=1e-6)
