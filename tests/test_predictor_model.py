"""The fitted model on both generators, the acceptance loop, and save/load."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from risnoma.predictor.arima import ARIMAConfig
from risnoma.predictor.history import MinMax, generate, split
from risnoma.predictor.model import MODELS, ModelConfig, Predictor, fit
from risnoma.predictor.store import ModelFileError, load, save
from risnoma.predictor.threads import limit_threads

pytestmark = pytest.mark.xdist_group("predictor_model")  # the module's fixtures run once: its tests stay on one worker

N = 50
# A smaller order grid keeps the suite fast; the default grid is exercised by the benchmark.
FAST = ModelConfig(arima=ARIMAConfig(p=(1, 2, 3), d=(0, 1), q=(0,)), retries=0)


@pytest.fixture(scope="module", autouse=True)
def _one_thread() -> None:
    limit_threads(1)


@pytest.fixture(scope="module")
def drift_model() -> Predictor:
    return fit(generate("drift", N, seed=3), FAST, seed=0, generator="drift")


def test_generators_are_seeded_and_in_range() -> None:
    for gen in ("uniform", "drift"):
        a, b = generate(gen, 10, seed=5), generate(gen, 10, seed=5)
        np.testing.assert_array_equal(a, b)
        assert a.shape == (60, 3, 4)
        assert not np.array_equal(a, generate(gen, 10, seed=6))
        assert (a[..., 0] >= 1).all() and (a[..., 0] <= 7).all() and (a[..., 1] >= 5).all() and (a[..., 1] <= 6).all()
        assert (
            (a[..., 2] >= 1.1).all() and (a[..., 2] <= 6.9).all() and (a[..., 3] >= 0).all() and (a[..., 3] <= 1).all()
        )


def test_split_and_normalisation() -> None:
    h = generate("uniform", 10, seed=0)
    parts = split(h)
    assert parts.train.shape == (40, 12) and parts.test.shape == (10, 12) and parts.ini.shape == (10, 12)
    scaler = MinMax.fit(parts.train)
    z = scaler.forward(parts.train)
    np.testing.assert_allclose(z.min(axis=0), 0.0)
    np.testing.assert_allclose(z.max(axis=0), 1.0)
    np.testing.assert_allclose(scaler.inverse(z), parts.train)


@pytest.mark.parametrize("seed", [0, 1])
def test_uniform_no_model_beats_training_mean(seed: int) -> None:
    metrics = fit(generate("uniform", N, seed=seed), FAST, seed=seed, generator="uniform").evaluate()
    base = metrics["train_mean"]["rmse"]
    for name in ("lstm", "arima", "fusion_critic", "fusion_inverse_error"):
        assert metrics[name]["rmse"] > 0.95 * base, (name, metrics[name]["rmse"], base)


def test_drift_fusion_beats_both_naive_baselines(drift_model: Predictor) -> None:
    metrics = drift_model.evaluate()
    for name in ("fusion_critic", "fusion_inverse_error"):
        assert metrics[name]["rmse"] < 0.9 * metrics["last_value"]["rmse"], metrics
        assert metrics[name]["rmse"] < 0.9 * metrics["train_mean"]["rmse"], metrics
    assert set(MODELS) <= set(metrics)
    assert abs(sum(metrics["weights"]["critic"]) - 1.0) < 1e-9


def test_acceptance_loop_retries_then_keeps_the_best() -> None:
    cfg = ModelConfig(arima=ARIMAConfig(p=(1,), d=(0,), q=(0,)), threshold=0.0, retries=2)
    cfg.lstm.epochs = 5
    model = fit(generate("drift", 20, seed=0), cfg, seed=7)
    attempts = model.info["attempts"]
    assert [a["seed"] for a in attempts] == [7, 1007, 2007]
    assert model.info["accepted"] is False
    assert model.info["indicator"] == min(a["indicator"] for a in attempts)
    cfg.threshold = 10.0
    assert len(fit(generate("drift", 20, seed=0), cfg, seed=7).info["attempts"]) == 1


def test_candidates_shape(drift_model: Predictor) -> None:
    cand = drift_model.candidates()
    assert cand.shape == (N, 3, 4) and np.isfinite(cand).all()


def test_save_load_identical_predictions(drift_model: Predictor, tmp_path: Path) -> None:
    tensors, meta = save(drift_model, tmp_path / "pred")
    assert tensors.exists() and meta.exists()
    loaded = load(tmp_path / "pred.safetensors")
    np.testing.assert_array_equal(loaded.candidates(), drift_model.candidates())
    assert loaded.evaluate() == drift_model.evaluate()
    assert [f.order for f in loaded.fits] == [f.order for f in drift_model.fits]


def test_load_bad_file_is_one_clear_error(tmp_path: Path) -> None:
    (tmp_path / "bad.json").write_text('{"format": "other"}')
    (tmp_path / "bad.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(ModelFileError, match="bad"):
        load(tmp_path / "bad")
