"""The LSTM-ARIMA model and the acceptance loop of Algorithm 1.

``fit`` selects and fits the ARIMA models once (they are deterministic), then trains the LSTM,
evaluates the fusion on the test part with the paper's indicator I and the RMSE, and retrains the
LSTM with a new seed while I > threshold, at most ``retries`` times, keeping the best attempt.
``Predictor.evaluate`` and ``Predictor.candidates`` are pure functions of the stored history and
parameters, so a saved and loaded model gives identical predictions.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from risnoma.predictor import arima, lstm
from risnoma.predictor.fusion import WEIGHTINGS, Weighting, dynamic_weights, fuse
from risnoma.predictor.history import MinMax, split

log = logging.getLogger("predictor.model")

MODELS = ("lstm", "arima", "fusion_critic", "fusion_inverse_error", "last_value", "train_mean")


@dataclass
class ModelConfig:
    """The LSTM-ARIMA model and its acceptance test."""

    lstm: lstm.LSTMConfig = field(default_factory=lstm.LSTMConfig)
    """the LSTM's size and training."""
    arima: arima.ARIMAConfig = field(default_factory=arima.ARIMAConfig)
    """the ARIMA order grid."""
    fusion_window: int = 20
    """length of the sliding window of one-step errors the dynamic fusion weights are computed on."""
    weighting: Weighting = "critic"
    """fusion weights the candidates and the acceptance test use: critic or inverse_error."""
    critic_normalise: bool = True
    """min-max normalise each model's accuracy column before CRITIC (Diakoulaki et al.)."""
    threshold: float = 0.35
    """acceptance threshold on the indicator I of the fusion (normalised data)."""
    retries: int = 3
    """most retrainings of the LSTM with a new seed when I > threshold."""


def rmse(pred: np.ndarray, true: np.ndarray) -> float:
    """Root mean square error over every pair and coordinate."""
    return float(np.sqrt(np.mean((pred - true) ** 2)))


def indicator(pred: np.ndarray, true: np.ndarray) -> float:
    """The paper's indicator I = sqrt(mean |S_pred - S_true|), eq. (Test)."""
    return float(np.sqrt(np.mean(np.abs(pred - true))))


@dataclass
class Predictor:
    """A fitted LSTM-ARIMA model together with the history it was fitted on."""

    config: ModelConfig
    history: np.ndarray  # (6N, X, 4) metres
    scaler: MinMax
    net: lstm.LSTMNet
    fits: list[arima.SeriesFit]
    seed: int
    info: dict[str, Any] = field(default_factory=dict)
    cache: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    """ARIMA one-step predictions (they depend on the history and the ARIMA fits only)."""

    @property
    def n(self) -> int:
        """The unit N."""
        return len(self.history) // 6

    @property
    def robots(self) -> int:
        """X, the number of robots."""
        return self.history.shape[1]

    def normalised(self) -> np.ndarray:
        """The whole history, flattened to (6N, 4X) and normalised with the training part's S_min, S_max."""
        return self.scaler.forward(self.history.reshape(len(self.history), -1))

    def _one_step(self) -> tuple[np.ndarray, np.ndarray, int]:
        z = self.normalised()
        start = self.config.lstm.window
        if "arima_one_step" not in self.cache:
            self.cache["arima_one_step"] = arima.one_step(self.fits, z, start=start)
        preds = np.stack(
            [
                lstm.one_step(self.net, z, start=start, window=self.config.lstm.window),
                self.cache["arima_one_step"],
            ]
        )  # (2, 6N + 1 - start, F): row r predicts z[start + r]
        errors = np.full((2, len(z), z.shape[1]), np.nan)
        errors[:, start:] = preds[:, :-1] - z[start:]
        return preds, errors, start

    def evaluate(self) -> dict[str, dict[str, float]]:
        """RMSE and I of every model and baseline on the test part, in normalised units and metres.

        Returns:
            {model: {"rmse", "indicator", "rmse_m"}} for the names in ``MODELS``, plus
            "weights": the mean fusion weights (lstm, arima) of each weighting.
        """
        n, z = self.n, self.normalised()
        preds, errors, start = self._one_step()
        test = np.arange(4 * n, 5 * n)
        truth = z[test]
        out: dict[str, np.ndarray] = {"lstm": preds[0, test - start], "arima": preds[1, test - start]}
        weights = {}
        for method in WEIGHTINGS:
            w = dynamic_weights(errors, test, self.config.fusion_window, method, self.config.critic_normalise)
            out[f"fusion_{method}"] = fuse(preds[:, test - start], w)
            weights[method] = w.mean(axis=0).tolist()
        out["last_value"] = z[test - 1]
        out["train_mean"] = np.broadcast_to(z[: 4 * n].mean(axis=0), truth.shape)
        span = self.scaler.s_max - self.scaler.s_min
        result: dict[str, Any] = {
            name: {
                "rmse": rmse(p, truth),
                "indicator": indicator(p, truth),
                "rmse_m": rmse(p * span, truth * span),
            }
            for name, p in out.items()
        }
        result["weights"] = weights
        return result

    def candidates(self) -> np.ndarray:
        """The N predicted missions after the history, (N, X, 4) metres, not yet snapped.

        LSTM (recursive) and ARIMA forecasts from the whole history through S_ini, fused with the
        weights of the last window of known one-step errors (Algorithm 1, line 20).
        """
        n, z = self.n, self.normalised()
        _, errors, _ = self._one_step()
        w = dynamic_weights(
            errors, np.array([len(z)]), self.config.fusion_window, self.config.weighting, self.config.critic_normalise
        )[0]
        preds = np.stack(
            [
                lstm.forecast(self.net, z, self.config.lstm.window, n),
                arima.forecast(self.fits, z, n),
            ]
        )
        fused = fuse(preds, w)
        return self.scaler.inverse(fused).reshape(n, self.robots, 4)

    def report(self) -> dict[str, Any]:
        """The model's report: per-model RMSE and I, weights, ARIMA orders, training time, seed."""
        return {
            **self.info,
            "metrics": self.evaluate(),
            "arima_orders": [list(f.order) for f in self.fits],
            "lstm": {
                "window": self.config.lstm.window,
                "hidden": self.config.lstm.hidden,
                "layers": self.config.lstm.layers,
            },
        }


def fit(
    history: np.ndarray, config: ModelConfig | None = None, seed: int = 0, generator: str = "unknown", progress=None
) -> Predictor:
    """Fit the LSTM-ARIMA model on a (6N, X, 4) history with the acceptance loop of Algorithm 1.

    Args:
        history: missions in metres; the first 4N train, the next N test, the last N are S_ini.
        config: model settings; defaults when None.
        seed: seed of the first LSTM attempt; attempt k uses seed + 1000 k.
        generator: name of the history's generator, recorded in the report.
        progress: optional callable(str) told about each stage.

    Returns:
        The accepted model (or, after every retry failed, the one with the smallest I).
    """
    config = config or ModelConfig()
    parts = split(history)
    scaler = MinMax.fit(parts.train)
    train = scaler.forward(parts.train)
    say = progress or (lambda _msg: None)
    t0 = time.perf_counter()
    say("ARIMA order selection")
    fits = arima.fit_arima(train, config.arima)
    arima_s = time.perf_counter() - t0
    best: Predictor | None = None
    cache: dict[str, np.ndarray] = {}
    attempts = []
    for attempt in range(config.retries + 1):
        attempt_seed = seed + 1000 * attempt
        say(f"LSTM attempt {attempt + 1} (seed {attempt_seed})")
        t1 = time.perf_counter()
        net, summary = lstm.fit_lstm(train, config.lstm, attempt_seed)
        candidate = Predictor(config, history, scaler, net, fits, attempt_seed, cache=cache)
        value = candidate.evaluate()[f"fusion_{config.weighting}"]["indicator"]
        attempts.append(
            {
                "seed": attempt_seed,
                "indicator": value,
                "lstm_s": time.perf_counter() - t1,
                "epochs": int(summary["epochs"]),
            }
        )
        if best is None or value < best.info["indicator"]:
            best = candidate
            best.info = {"indicator": value}
        if value <= config.threshold:
            break
    assert best is not None
    accepted = best.info["indicator"] <= config.threshold
    if not accepted:
        log.warning(
            "no attempt reached I <= %.3f after %d retries; keeping the best (I = %.3f)",
            config.threshold,
            config.retries,
            best.info["indicator"],
        )
    best.info = {
        "generator": generator,
        "n": parts.n,
        "robots": history.shape[1],
        "seed": best.seed,
        "accepted": accepted,
        "indicator": best.info["indicator"],
        "threshold": config.threshold,
        "weighting": config.weighting,
        "attempts": attempts,
        "train_s": time.perf_counter() - t0,
        "arima_s": arima_s,
    }
    return best
