"""ARIMA: a synthetic AR(2) series gives back its coefficients; order selection and one-step."""

from __future__ import annotations

import numpy as np

from risnoma.predictor import arima

PHI = (0.6, -0.3)


def _ar2(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = np.zeros(n + 100)
    e = rng.normal(0.0, 0.1, size=n + 100)
    for t in range(2, len(x)):
        x[t] = PHI[0] * x[t - 1] + PHI[1] * x[t - 2] + e[t]
    return 0.5 + x[100:]


def test_arima_recovers_ar2_coefficients() -> None:
    fit = arima.fit_series(_ar2(1500, seed=1), (2, 0, 0))
    coef = fit.coefficients()
    assert abs(coef["ar.L1"] - PHI[0]) < 0.06
    assert abs(coef["ar.L2"] - PHI[1]) < 0.06
    assert abs(coef["const"] - 0.5) < 0.02
    assert abs(coef["sigma2"] - 0.01) < 0.002


def test_aic_selects_a_stationary_model_with_ar_terms() -> None:
    fit = arima.select_order(_ar2(600, seed=2), arima.ARIMAConfig(p=(0, 1, 2), d=(0, 1), q=(0, 1)))
    assert fit.order[1] == 0 and fit.order[0] >= 1


def test_one_step_uses_fixed_parameters() -> None:
    x = _ar2(400, seed=3)
    fit = arima.fit_series(x[:300], (2, 0, 0))
    pred = arima.one_step([fit], x[:, None], start=300)
    c = fit.coefficients()
    # One step ahead of an AR(2) with a mean: mu + phi1 (x[t-1] - mu) + phi2 (x[t-2] - mu).
    t = np.arange(300, 401)
    prev1 = x[t - 1]
    prev2 = x[t - 2]
    expected = c["const"] + c["ar.L1"] * (prev1 - c["const"]) + c["ar.L2"] * (prev2 - c["const"])
    np.testing.assert_allclose(pred[:, 0], expected, atol=1e-6)
