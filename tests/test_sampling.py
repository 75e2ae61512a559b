"""Alpha-balanced sampling: empirical class frequencies follow n_k^(1-alpha) / sum_c n_c^(1-alpha)."""

import numpy as np
import pytest
from scipy.stats import chisquare

from export.sampling import BalancedSampler, expected_class_marginal, sample_probabilities

# Imbalanced like the paper's RoboTwin clusters (36.3 / 46.0 / 4.4 / 13.3 %).
COUNTS = np.array([3630, 4600, 440, 1330])
LABELS = np.repeat(np.arange(4), COUNTS)
DRAWS = 200_000


def test_marginal_formula_matches_its_definition_and_extremes():
    p = expected_class_marginal(LABELS, alpha=0.5)
    np.testing.assert_allclose(p, np.sqrt(COUNTS) / np.sqrt(COUNTS).sum())
    np.testing.assert_allclose(expected_class_marginal(LABELS, alpha=0.0), COUNTS / COUNTS.sum())
    np.testing.assert_allclose(expected_class_marginal(LABELS, alpha=1.0), np.full(4, 0.25))
    # Per-frame probabilities summed per class give the same marginal.
    per_class = np.bincount(LABELS, weights=sample_probabilities(LABELS, 0.5))
    np.testing.assert_allclose(per_class, p)


@pytest.mark.parametrize("alpha", [0.0, 0.5, 1.0])
def test_empirical_frequencies_match_the_formula(alpha):
    drawn = BalancedSampler(LABELS, alpha=alpha, seed=7).draw(DRAWS)
    observed = np.bincount(LABELS[drawn], minlength=4)
    expected = expected_class_marginal(LABELS, alpha) * DRAWS
    fit = chisquare(observed, expected)
    print(f"alpha={alpha}: observed {observed / DRAWS}, expected {expected / DRAWS}, p={fit.pvalue:.3f}")
    assert fit.pvalue > 1e-3
    # The test has power: the natural distribution is rejected whenever alpha > 0.
    if alpha > 0:
        assert chisquare(observed, COUNTS / COUNTS.sum() * DRAWS).pvalue < 1e-6


def test_empty_classes_are_never_drawn_even_at_alpha_one():
    labels = np.array([0, 0, 0, 2])
    np.testing.assert_allclose(expected_class_marginal(labels, 1.0, num_classes=4), [0.5, 0, 0.5, 0])
    drawn = BalancedSampler(labels, alpha=1.0, seed=0).draw(4000)
    assert 0.45 < np.mean(labels[drawn] == 2) < 0.55


def test_sampler_is_seeded_and_resumes_exactly():
    a = BalancedSampler(LABELS, seed=3)
    b = BalancedSampler(LABELS, seed=3)
    np.testing.assert_array_equal(a.draw(64), b.draw(64))
    state = a.state_dict()
    expected_next = a.draw(64)
    resumed = BalancedSampler(LABELS, seed=99)
    resumed.load_state_dict(state)
    np.testing.assert_array_equal(resumed.draw(64), expected_next)
    assert not np.array_equal(BalancedSampler(LABELS, seed=4).draw(64), b.draw(64))


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="alpha must lie"):
        sample_probabilities(LABELS, alpha=1.5)
    with pytest.raises(ValueError, match="integer class ids"):
        sample_probabilities(np.array([0.5, 1.0]))
    with pytest.raises(ValueError, match="alpha=0.5"):
        BalancedSampler(LABELS, alpha=0.0).load_state_dict(BalancedSampler(LABELS).state_dict())
