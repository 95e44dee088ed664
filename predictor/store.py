"""Save and load a fitted model: safetensors for arrays, JSON for everything else; no pickle.

``save(model, "runs/pred")`` writes ``runs/pred.safetensors`` (the history, S_min/S_max, the LSTM's
state dict and each ARIMA's parameters) and ``runs/pred.json`` (format version, configuration,
ARIMA orders and parameter names, seed, report). ``load`` re-creates the ARIMA models from their
orders and parameters (``ARIMA(series, order).filter(params)`` when predicting), so loaded
predictions are identical to the saved model's.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from risnoma.predictor import arima, lstm
from risnoma.predictor.endpoints import _json_safe
from risnoma.predictor.history import MinMax
from risnoma.predictor.model import ModelConfig, Predictor

FORMAT = "risnoma.predictor"
VERSION = 1


class ModelFileError(ValueError):
    """A saved model that cannot be read; the message names the file and the problem."""


def _paths(path: str | Path) -> tuple[Path, Path]:
    base = Path(path)
    if base.suffix in (".safetensors", ".json"):
        base = base.with_suffix("")
    return base.with_name(base.name + ".safetensors"), base.with_name(base.name + ".json")


def save(model: Predictor, path: str | Path) -> tuple[Path, Path]:
    """Write the model to ``<path>.safetensors`` and ``<path>.json``; returns both paths."""
    tensors_path, json_path = _paths(path)
    tensors_path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {
        "history": torch.as_tensor(model.history, dtype=torch.float64),
        "s_min": torch.as_tensor(model.scaler.s_min, dtype=torch.float64),
        "s_max": torch.as_tensor(model.scaler.s_max, dtype=torch.float64),
    }
    tensors.update({f"lstm.{k}": v.detach().clone().contiguous() for k, v in model.net.state_dict().items()})
    tensors.update({f"arima.{c}": torch.as_tensor(f.params, dtype=torch.float64) for c, f in enumerate(model.fits)})
    save_file(tensors, str(tensors_path), metadata={"format": FORMAT, "version": str(VERSION)})
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "seed": model.seed,
        "config": dataclasses.asdict(model.config),
        "arima": [
            {"order": list(f.order), "trend": f.trend, "param_names": f.param_names, "aic": f.aic} for f in model.fits
        ],
        "info": model.info,
    }
    json_path.write_text(json.dumps(_json_safe(meta), indent=1))
    return tensors_path, json_path


def _config(raw: dict[str, Any]) -> ModelConfig:
    raw = dict(raw)
    lstm_cfg = lstm.LSTMConfig(**raw.pop("lstm"))
    a = raw.pop("arima")
    arima_cfg = arima.ARIMAConfig(p=tuple(a["p"]), d=tuple(a["d"]), q=tuple(a["q"]))
    return ModelConfig(lstm=lstm_cfg, arima=arima_cfg, **raw)


def load(path: str | Path) -> Predictor:
    """Read a model written by ``save``.

    Raises:
        ModelFileError: a file is missing, of another format or version, or inconsistent.
    """
    tensors_path, json_path = _paths(path)
    try:
        meta = json.loads(json_path.read_text())
        tensors = load_file(str(tensors_path))
    except (OSError, json.JSONDecodeError, SafetensorError) as exc:
        raise ModelFileError(f"cannot read predictor model {tensors_path.with_suffix('')}: {exc}") from None
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ModelFileError(
            f"{json_path}: not a {FORMAT} v{VERSION} model "
            f"(format {meta.get('format')!r}, version {meta.get('version')!r})"
        )
    try:
        config = _config(meta["config"])
        history = tensors["history"].numpy()
        scaler = MinMax(s_min=tensors["s_min"].numpy(), s_max=tensors["s_max"].numpy())
        net = lstm.LSTMNet(history.shape[1] * 4, config.lstm.hidden, config.lstm.layers, config.lstm.centre)
        net.load_state_dict({k[5:]: v for k, v in tensors.items() if k.startswith("lstm.")})
        net.eval()
        fits = [
            arima.SeriesFit(
                order=tuple(a["order"]),
                trend=a["trend"],
                params=tensors[f"arima.{c}"].numpy(),
                param_names=list(a["param_names"]),
                aic=float(a["aic"] or np.nan),
            )
            for c, a in enumerate(meta["arima"])
        ]
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ModelFileError(f"{tensors_path}: inconsistent predictor model ({exc})") from None
    if len(fits) != history.shape[1] * 4:
        raise ModelFileError(f"{json_path}: {len(fits)} ARIMA models for {history.shape[1] * 4} series")
    return Predictor(config, history, scaler, net, fits, int(meta["seed"]), info=dict(meta.get("info", {})))
