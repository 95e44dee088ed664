"""The ARIMA predictor (paper Section III-A, eqs. (13)-(ARIMA)), one model per coordinate series.

The order (p, d, q) of each series is chosen by AIC over a small grid (d in {0, 1}) and fitted on
the normalised training part only. Predictions through the test part and S_ini are one step ahead
with the fitted parameters held fixed: the model is re-created on the longer series with
``ARIMA(series, order).filter(params)`` (what ``results.apply`` does), never refitted, and that is
also how a saved model is loaded back.
"""

from __future__ import annotations

import itertools
import logging
import warnings
from dataclasses import dataclass, field

import numpy as np
from statsmodels.tsa.arima.model import ARIMA

log = logging.getLogger("predictor.arima")


@dataclass
class ARIMAConfig:
    """The order grid searched by AIC."""

    p: tuple[int, ...] = (1, 2, 3)
    """autoregressive orders a tried (eq. (13))."""
    d: tuple[int, ...] = (0, 1)
    """differencing orders tried (eq. (d)); the paper's remark 1 motivates d = 1."""
    q: tuple[int, ...] = (0, 1)
    """moving-average orders b tried (eq. (14))."""


@dataclass
class SeriesFit:
    """One coordinate series' fitted ARIMA: enough to re-create it without refitting."""

    order: tuple[int, int, int]
    trend: str
    params: np.ndarray
    param_names: list[str] = field(default_factory=list)
    aic: float = float("nan")

    def coefficients(self) -> dict[str, float]:
        """Parameters by statsmodels name (``ar.L1``, ``ma.L1``, ``const``, ``sigma2``)."""
        return dict(zip(self.param_names, map(float, self.params), strict=True))


def _trend(d: int) -> str:
    # A constant (mean mu_n of eq. (13)) for levels; with d = 1 a constant would be a drift.
    return "c" if d == 0 else "n"


def fit_series(series: np.ndarray, order: tuple[int, int, int]) -> SeriesFit:
    """Fit one ARIMA of a fixed order to a 1-D series by maximum likelihood."""
    trend = _trend(order[1])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # convergence chatter on short series; AIC judges the fit
        res = ARIMA(series, order=order, trend=trend).fit()
    return SeriesFit(
        order=order,
        trend=trend,
        params=np.asarray(res.params, dtype=np.float64),
        param_names=list(res.param_names),
        aic=float(res.aic),
    )


def select_order(series: np.ndarray, cfg: ARIMAConfig) -> SeriesFit:
    """Fit every order of the grid to a 1-D series and keep the smallest AIC."""
    best: SeriesFit | None = None
    for order in itertools.product(cfg.p, cfg.d, cfg.q):
        try:
            fit = fit_series(series, order)
        except (ValueError, np.linalg.LinAlgError) as exc:
            log.debug("ARIMA%s failed: %s", order, exc)
            continue
        if np.isfinite(fit.aic) and (best is None or fit.aic < best.aic):
            best = fit
    if best is None:
        raise RuntimeError(f"no ARIMA order of the grid {cfg} could be fitted")
    return best


def fit_arima(train: np.ndarray, cfg: ARIMAConfig, progress=None) -> list[SeriesFit]:
    """Select and fit one ARIMA per column of a normalised (T, F) training series.

    Args:
        train: the normalised training part, flattened to (T, F).
        cfg: the order grid.
        progress: optional callable invoked after each column (for a progress bar).
    """
    fits = []
    for c in range(train.shape[1]):
        fits.append(select_order(train[:, c], cfg))
        if progress is not None:
            progress()
    log.debug("ARIMA orders %s", [f.order for f in fits])
    return fits


def _filtered(fit: SeriesFit, series: np.ndarray):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ARIMA(series, order=fit.order, trend=fit.trend).filter(fit.params)


def one_step(fits: list[SeriesFit], series: np.ndarray, start: int) -> np.ndarray:
    """One-step-ahead predictions of series[t] given series[:t], for t in [start, T].

    Args:
        fits: one fitted model per column.
        series: the normalised (T, F) series (train, then test, then S_ini as they are known).
        start: first index predicted.

    Returns:
        (T + 1 - start, F); the last row is the forecast one step past the series.
    """
    out = np.empty((len(series) + 1 - start, len(fits)))
    for c, fit in enumerate(fits):
        res = _filtered(fit, series[:, c])
        out[:, c] = res.get_prediction(start=start, end=len(series)).predicted_mean
    return out


def forecast(fits: list[SeriesFit], series: np.ndarray, steps: int) -> np.ndarray:
    """Multi-step forecast of the ``steps`` values after the (T, F) series, per column."""
    return np.stack([_filtered(fit, series[:, c]).forecast(steps) for c, fit in enumerate(fits)], axis=1)
