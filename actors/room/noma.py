"""NOMA and OMA rates at the AP (room.md section 4), for one room (numpy) and batched (torch).

A decoding order is a permutation; the robot first in it is decoded first. The message of robot
i at position k is interfered by the robots after it, and every one of them must decode it first,
so its rate is the least over u in {i} and those after it of

    log2(1 + G_u p_i / (G_u sum_{j after i} p_j + sigma^2)).

That expression grows with G_u, so the least is taken at the smallest G in the suffix of the
order starting at i: a reverse cumulative minimum.
"""

from __future__ import annotations

import itertools

import numpy as np
import torch


def powers_from_levels(levels: np.ndarray | torch.Tensor, total: float):
    """p_i = P (n_i + 1) / sum_j (n_j + 1): the split always uses the whole power (eq. 8d)."""
    w = levels + 1
    return total * w / w.sum(-1, keepdims=True) if isinstance(w, np.ndarray) else total * w / w.sum(-1, keepdim=True)


def permutations(n: int) -> np.ndarray:
    """All n! orders in lexicographic order: (n!, n)."""
    return np.array(list(itertools.permutations(range(n))), dtype=np.int64)


def noma_rates(gains: np.ndarray, powers: np.ndarray, order: np.ndarray, noise: float) -> np.ndarray:
    """Per-robot rates (X,) of one room for one decoding order (numpy reference, a loop over robots)."""
    x = len(gains)
    rates = np.zeros(x)
    for k, i in enumerate(order):
        after = order[k + 1 :]
        interference = powers[after].sum()
        worst = min(gains[u] for u in order[k:])
        rates[i] = np.log2(1 + worst * powers[i] / (worst * interference + noise))
    return rates


def oma_rates(gains: np.ndarray | torch.Tensor, total: float, noise: float):
    """TDMA: R_i = (1/X) log2(1 + P G_i / sigma^2); the power actions are ignored."""
    x = gains.shape[-1]
    lib = np if isinstance(gains, np.ndarray) else torch
    return lib.log2(1 + total * gains / noise) / x


def best_order(gains: np.ndarray, powers: np.ndarray, noise: float) -> tuple[np.ndarray, np.ndarray]:
    """Exhaustive search over all X! orders; ties go to the first in lexicographic order."""
    best = None
    for perm in permutations(len(gains)):
        rates = noma_rates(gains, powers, perm, noise)
        if best is None or rates.sum() > best[1].sum() + 1e-15:
            best = (perm, rates)
    assert best is not None
    return best


# ---- batched (torch) ------------------------------------------------------------------------
def batched_noma_rates(gains: torch.Tensor, powers: torch.Tensor, perms: torch.Tensor, noise: float) -> torch.Tensor:
    """Rates for every room and every candidate order at once.

    Args:
        gains, powers: (B, X).
        perms: (P, X) orders, or (B, P, X) per room.
    Returns:
        (B, P, X) rates indexed by robot.
    """
    b, x = gains.shape
    if perms.dim() == 2:
        perms = perms.unsqueeze(0).expand(b, -1, -1)
    g = torch.gather(gains.unsqueeze(1).expand(-1, perms.shape[1], -1), 2, perms)  # in decoding order
    p = torch.gather(powers.unsqueeze(1).expand(-1, perms.shape[1], -1), 2, perms)
    worst = torch.flip(torch.cummin(torch.flip(g, [2]), dim=2).values, [2])  # min over the suffix
    after = torch.flip(torch.cumsum(torch.flip(p, [2]), dim=2), [2]) - p  # power decoded later
    rates_in_order = torch.log2(1 + worst * p / (worst * after + noise))
    return torch.zeros_like(rates_in_order).scatter_(2, perms, rates_in_order)


__all__ = ["powers_from_levels", "permutations", "noma_rates", "oma_rates", "best_order", "batched_noma_rates"]
