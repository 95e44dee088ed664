"""Fusion of the LSTM and ARIMA predictions, eq. (F), with CRITIC or inverse-error weights.

CRITIC (Diakoulaki, Mavrotas and Papayannakis, 1995): the alternatives are the time points of a
window, the criteria are the models, and the value of model j at time k is its accuracy
a_jk = 1 - mean_c |e_jkc| (normalised errors). Each column is min-max normalised, then

    C_j = sigma_j * sum_k (1 - r_jk),   w_j = C_j / sum_l C_l

with sigma_j the standard deviation of column j and r_jk the Pearson correlation of columns j and k.
"Dynamic" weights are recomputed for every predicted pair from the window of the ``window``
one-step errors known before it (Algorithm 1, line 11).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

Weighting = Literal["critic", "inverse_error"]
WEIGHTINGS: tuple[Weighting, ...] = ("critic", "inverse_error")


def critic_weights(values: np.ndarray, normalise: bool = True) -> np.ndarray:
    """CRITIC weights of the columns (criteria) of a (K alternatives, J criteria) matrix.

    Args:
        values: larger is better in every column.
        normalise: min-max normalise each column first, as Diakoulaki et al. do.

    Returns:
        (J,) weights summing to 1; equal weights when no column varies.
    """
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"CRITIC needs a (K >= 2, J) matrix, got shape {x.shape}")
    if normalise:
        span = x.max(axis=0) - x.min(axis=0)
        x = np.where(span > 0, (x - x.min(axis=0)) / np.where(span > 0, span, 1.0), 0.0)
    sigma = x.std(axis=0)
    centred = x - x.mean(axis=0)
    norms = np.sqrt((centred**2).sum(axis=0))
    denom = np.outer(norms, norms)
    # A constant column has no defined correlation; it carries no information (sigma = 0) anyway.
    r = np.divide(centred.T @ centred, denom, out=np.zeros_like(denom), where=denom > 0)
    np.fill_diagonal(r, 1.0)
    contrast = sigma * (1.0 - r).sum(axis=1)
    total = contrast.sum()
    if not np.isfinite(total) or total <= 0:
        return np.full(x.shape[1], 1.0 / x.shape[1])
    return contrast / total


def inverse_error_weights(errors: np.ndarray) -> np.ndarray:
    """Weights proportional to 1 / MSE_j for (J, K, F) errors over a window; (J,)."""
    mse = np.nanmean(np.asarray(errors, dtype=np.float64) ** 2, axis=(1, 2))
    inv = 1.0 / np.maximum(mse, 1e-12)
    return inv / inv.sum()


def window_weights(errors: np.ndarray, method: Weighting, normalise: bool = True) -> np.ndarray:
    """Weights of J models from their (J, K, F) one-step errors over one window."""
    if method == "critic":
        accuracy = 1.0 - np.abs(errors).mean(axis=2)  # (J, K)
        return critic_weights(accuracy.T, normalise=normalise)
    if method == "inverse_error":
        return inverse_error_weights(errors)
    raise ValueError(f"unknown weighting {method!r} (expected one of {WEIGHTINGS})")


def dynamic_weights(
    errors: np.ndarray,
    targets: np.ndarray,
    window: int,
    method: Weighting,
    normalise: bool = True,
) -> np.ndarray:
    """Sliding-window weights for each target index.

    Args:
        errors: (J, T, F) one-step errors of J models; NaN where a model had no prediction.
        targets: indices t to weight; the weights of t use errors[:, t - window : t] only.
        window: length of the sliding window.
        method: ``"critic"`` or ``"inverse_error"``.
        normalise: min-max normalise CRITIC's columns.

    Returns:
        (len(targets), J) weights, each row summing to 1.
    """
    out = np.empty((len(targets), errors.shape[0]))
    for row, t in enumerate(targets):
        block = errors[:, max(0, t - window) : t]
        block = block[:, ~np.isnan(block).any(axis=(0, 2))]
        if block.shape[1] < 2:
            out[row] = 1.0 / errors.shape[0]
        else:
            out[row] = window_weights(block, method, normalise)
    return out


def fuse(predictions: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Eq. (F): S_n = sum_j w_nj S_n^j for (J, K, F) predictions and (K, J) or (J,) weights."""
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim == 1:
        w = np.broadcast_to(w, (predictions.shape[1], predictions.shape[0]))
    return np.einsum("kj,jkf->kf", w, predictions)
