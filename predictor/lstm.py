"""The LSTM predictor (paper Section III-A, eqs. (9a)-(12)).

One network for all robots: a window of the previous ``window`` normalised pairs (4X features)
goes through an LSTM, and a linear output layer predicts the next pair. The output layer carries
the L2 regularisation the paper names (weight decay on that layer only); early stopping watches a
held-out chronological tail of the training part.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

log = logging.getLogger("predictor.lstm")


@dataclass
class LSTMConfig:
    """Size and training of the LSTM."""

    window: int = 14
    """w: how many previous pairs the LSTM reads to predict the next one (two periods of `drift`)."""
    hidden: int = 32
    """U: size of the hidden memory."""
    layers: int = 1
    """number of stacked LSTM layers."""
    epochs: int = 200
    """most training epochs (early stopping usually ends sooner)."""
    batch: int = 32
    """minibatch size in windows."""
    lr: float = 3e-3
    """Adam learning rate."""
    l2: float = 1e-3
    """L2 regularisation (weight decay) on the output fully connected layer."""
    patience: int = 25
    """epochs without validation improvement before early stopping."""
    val_fraction: float = 0.15
    """chronological tail of the training windows held out for early stopping."""
    centre: str = "mean"
    """what the network sees: windows minus their own mean ("mean"), minus their last pair ("last"),
    or raw levels ("none"); the offset is added back to the output, so a wandering mean is not
    something the network has to extrapolate."""


class LSTMNet(nn.Module):
    """LSTM over windows of pairs, then a linear layer to the next pair (eq. (12), normalised)."""

    def __init__(self, features: int, hidden: int, layers: int, centre: str = "mean") -> None:
        super().__init__()
        if centre not in ("mean", "last", "none"):
            raise ValueError(f"unknown LSTM centring {centre!r} (expected mean, last or none)")
        self.centre = centre
        self.lstm = nn.LSTM(features, hidden, num_layers=layers, batch_first=True)
        self.head = nn.Linear(hidden, features)

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        """Map (B, w, F) windows to (B, F) next pairs."""
        if self.centre == "mean":
            offset = windows.mean(dim=1, keepdim=True)
        elif self.centre == "last":
            offset = windows[:, -1:]
        else:
            offset = torch.zeros_like(windows[:, -1:])
        out, _ = self.lstm(windows - offset)
        return self.head(out[:, -1]) + offset[:, 0]


def _windows(series: np.ndarray, window: int) -> tuple[torch.Tensor, torch.Tensor]:
    """All (inputs, target) windows of a (T, F) series: inputs (T-w, w, F), targets (T-w, F)."""
    idx = np.arange(window, len(series))
    inputs = np.stack([series[t - window : t] for t in idx])
    return torch.as_tensor(inputs, dtype=torch.float32), torch.as_tensor(series[idx], dtype=torch.float32)


def fit_lstm(train: np.ndarray, cfg: LSTMConfig, seed: int) -> tuple[LSTMNet, dict[str, float]]:
    """Train an LSTM on a normalised (T, F) training series.

    Args:
        train: the normalised training part S~_1 .. S~_4N, flattened to (T, F).
        cfg: size and training settings.
        seed: seeds the initialisation and the minibatch order.

    Returns:
        The network at its best validation epoch, and a summary (epochs run, best val MSE).
    """
    if len(train) <= cfg.window + 4:
        raise ValueError(f"training part of {len(train)} pairs is too short for window {cfg.window}")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    inputs, targets = _windows(train, cfg.window)
    n_val = max(1, int(round(cfg.val_fraction * len(inputs))))
    x_tr, y_tr, x_val, y_val = inputs[:-n_val], targets[:-n_val], inputs[-n_val:], targets[-n_val:]
    net = LSTMNet(train.shape[1], cfg.hidden, cfg.layers, cfg.centre)
    optimiser = torch.optim.Adam(
        [
            {"params": net.lstm.parameters(), "weight_decay": 0.0},
            {"params": net.head.parameters(), "weight_decay": cfg.l2},
        ],
        lr=cfg.lr,
    )
    loss_fn = nn.MSELoss()
    best, best_state, stale, epoch = float("inf"), copy.deepcopy(net.state_dict()), 0, 0
    for epoch in range(1, cfg.epochs + 1):  # noqa: B007 (read after the loop: the epochs run)
        net.train()
        order = rng.permutation(len(x_tr))
        for start in range(0, len(order), cfg.batch):
            batch = torch.as_tensor(order[start : start + cfg.batch])
            optimiser.zero_grad()
            loss = loss_fn(net(x_tr[batch]), y_tr[batch])
            loss.backward()
            optimiser.step()
        net.eval()
        with torch.no_grad():
            val = float(loss_fn(net(x_val), y_val))
        if val < best - 1e-7:
            best, best_state, stale = val, copy.deepcopy(net.state_dict()), 0
        else:
            stale += 1
            if stale >= cfg.patience:
                break
    net.load_state_dict(best_state)
    net.eval()
    log.debug("lstm seed %d: %d epochs, best val mse %.5f", seed, epoch, best)
    return net, {"epochs": float(epoch), "val_mse": best}


@torch.no_grad()
def one_step(net: LSTMNet, series: np.ndarray, window: int, start: int) -> np.ndarray:
    """One-step-ahead predictions of series[t] from the true series[t-w:t], for t in [start, T].

    The last row (t = T) is the forecast one step past the series. Rows with t < w are NaN.
    """
    padded = np.full((len(series) + 1 - start, series.shape[1]), np.nan)
    first = max(start, window)
    if first <= len(series):
        inputs = np.stack([series[t - window : t] for t in range(first, len(series) + 1)])
        out = net(torch.as_tensor(inputs, dtype=torch.float32)).double().numpy()
        padded[first - start :] = out
    return padded


@torch.no_grad()
def forecast(net: LSTMNet, series: np.ndarray, window: int, steps: int) -> np.ndarray:
    """Recursive forecast of the ``steps`` pairs after ``series``, feeding predictions back in."""
    context = torch.as_tensor(series[-window:], dtype=torch.float32).unsqueeze(0)
    out = []
    for _ in range(steps):
        nxt = net(context)
        out.append(nxt[0])
        context = torch.cat([context[:, 1:], nxt.unsqueeze(1)], dim=1)
    return torch.stack(out).double().numpy()
