"""CRITIC and inverse-error weights on small hand-computed examples; eq. (F)."""

from __future__ import annotations

import numpy as np
import pytest

from risnoma.predictor.fusion import critic_weights, dynamic_weights, fuse, inverse_error_weights

# Columns a, b, c over four alternatives; c = 2a, so r_ac = 1, r_ab = r_bc = 0.
VALUES = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 2.0], [0.0, 1.0, 0.0], [1.0, 1.0, 2.0]])


def test_critic_hand_computed_raw() -> None:
    # sigma = (0.5, 0.5, 1.0); sum_k (1 - r_jk) = (1, 2, 1); C = (0.5, 1.0, 1.0); sum 2.5.
    np.testing.assert_allclose(critic_weights(VALUES, normalise=False), [0.2, 0.4, 0.4])


def test_critic_hand_computed_normalised() -> None:
    # Min-max normalising makes c equal to a: sigma = 0.5 each, C = (0.5, 1.0, 0.5); sum 2.0.
    np.testing.assert_allclose(critic_weights(VALUES, normalise=True), [0.25, 0.5, 0.25])


def test_critic_two_models_is_contrast_ratio() -> None:
    # With two criteria, sum_k (1 - r_jk) = 1 - r_12 for both, so w_j = sigma_j / (sigma_1 + sigma_2).
    a = np.array([0.9, 0.7, 0.8, 0.6])
    b = np.array([0.5, 0.5, 0.6, 0.8])
    w = critic_weights(np.stack([a, b], axis=1), normalise=False)
    np.testing.assert_allclose(w, np.array([a.std(), b.std()]) / (a.std() + b.std()))


def test_critic_constant_columns_get_equal_weights() -> None:
    np.testing.assert_allclose(critic_weights(np.ones((5, 2))), [0.5, 0.5])


def test_critic_rejects_one_row() -> None:
    with pytest.raises(ValueError, match="CRITIC needs"):
        critic_weights(np.ones((1, 2)))


def test_inverse_error_weights() -> None:
    # MSE 1 and 4 -> weights proportional to 1 and 1/4 -> (0.8, 0.2).
    errors = np.stack([np.ones((3, 2)), 2 * np.ones((3, 2))])
    np.testing.assert_allclose(inverse_error_weights(errors), [0.8, 0.2])


def test_dynamic_weights_use_only_the_past_window() -> None:
    rng = np.random.default_rng(0)
    errors = rng.normal(size=(2, 40, 3))
    targets = np.array([10, 25, 40])
    w = dynamic_weights(errors, targets, window=8, method="inverse_error")
    later = errors.copy()
    later[:, 10:] = 100.0  # errors at or after t = 10 must not change the weights of t = 10
    np.testing.assert_allclose(dynamic_weights(later, targets[:1], 8, "inverse_error"), w[:1])
    np.testing.assert_allclose(w.sum(axis=1), 1.0)


def test_fuse_is_eq_f() -> None:
    preds = np.stack([np.zeros((2, 3)), np.ones((2, 3))])
    out = fuse(preds, np.array([[0.25, 0.75], [1.0, 0.0]]))
    np.testing.assert_allclose(out, [[0.75] * 3, [0.0] * 3])
