"""The room's channel and NOMA: the worked example, blockage, schemes, orders (room.md 2-5, 9)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from risnoma.actors.room import RoomModel, RoomReference, evaluate
from risnoma.actors.room.geometry import segment_blocked
from risnoma.actors.room.noma import noma_rates, oma_rates, permutations, powers_from_levels
from risnoma.policy.room_config import RoomConfig

EXAMPLE = dict(positions=[(1.05, 5.45), (4.05, 5.45), (6.95, 5.45)], phases=[0, 2, 4, 6], power_levels=[3, 2, 0])


def test_worked_example_python():
    r = evaluate(RoomConfig(), **EXAMPLE)
    np.testing.assert_allclose(r.gains, [2.149323e-06, 5.394262e-08, 7.837555e-08], rtol=1e-4)
    assert r.order == [1, 2, 0]
    np.testing.assert_allclose(r.rates, [0.4221, 0.0091, 0.0044], rtol=1e-3, atol=5e-5)
    assert r.sum_rate == pytest.approx(0.4356, rel=1e-4)
    assert evaluate(RoomConfig(), **EXAMPLE, order="fixed").sum_rate == pytest.approx(0.0258, rel=1e-3)
    oma = evaluate(RoomConfig(scheme="RIS-OMA"), **EXAMPLE)
    np.testing.assert_allclose(oma.rates, [0.2494, 0.0081, 0.0118], rtol=1e-3, atol=5e-5)


def test_worked_example_batched_model():
    config = RoomConfig()
    model = RoomModel(config)
    cells = torch.tensor([[model.geometry.cell_of(x, y) for x, y in EXAMPLE["positions"]]])
    gains, rates, order = model.evaluate(
        cells, torch.tensor([EXAMPLE["phases"]]), torch.tensor([EXAMPLE["power_levels"]])
    )
    np.testing.assert_allclose(gains[0].numpy(), [2.149323e-06, 5.394262e-08, 7.837555e-08], rtol=1e-4)
    assert order[0].tolist() == [1, 2, 0]
    assert float(rates.sum()) == pytest.approx(0.4356, rel=1e-4)


@pytest.mark.parametrize("scheme", ["RIS-NOMA", "RIS-NOMA-1bit", "RIS-OMA", "Without-RIS-NOMA", "RIS-Fix-NOMA"])
@pytest.mark.parametrize("order", ["optimal", "fixed"])
def test_python_and_batched_agree_on_random_states(scheme, order):
    config = RoomConfig(scheme=scheme, elements=30)
    ref = RoomReference(config)
    model = RoomModel(config)
    rng = np.random.default_rng(7)
    free = np.flatnonzero(ref.geometry.free.reshape(-1))
    n = 40
    cells = np.stack([rng.choice(free, 3, replace=False) for _ in range(n)])
    phases = rng.integers(0, config.n_phases, (n, config.n_sub))
    levels = rng.integers(0, config.power_levels, (n, 3))
    if config.phase_mode == "fixed":
        phases_b = np.zeros_like(phases)
    else:
        phases_b = phases
    _, rates, used = model.evaluate(torch.as_tensor(cells), torch.as_tensor(phases_b), torch.as_tensor(levels), order)
    for k in range(n):
        r = ref.evaluate_cells(cells[k], phases[k], levels[k], order)
        np.testing.assert_allclose(rates[k].numpy(), r.rates, rtol=1e-9, atol=1e-12)
        assert used[k].tolist() == r.order


def test_blockage_segments():
    pillar = np.array([[1.0, 2.0, 1.5, 2.5, 0.0, 3.0]])
    assert segment_blocked(np.array([0.0, 2.0, 1.0]), np.array([3.0, 2.0, 1.0]), pillar)  # straight through
    assert not segment_blocked(np.array([0.0, 0.0, 1.0]), np.array([3.0, 0.5, 1.0]), pillar)  # passes below
    assert not segment_blocked(np.array([0.0, 2.0, 3.5]), np.array([3.0, 2.0, 3.5]), pillar)  # above the top
    assert not segment_blocked(np.array([0.0, 1.5, 1.0]), np.array([3.0, 1.5, 1.0]), pillar)  # grazes a face
    assert not segment_blocked(np.array([0.0, 0.0, 1.0]), np.array([4.0, 3.0, 1.0]), pillar)  # touches a corner
    low = np.array([[2.0, 3.0, 2.5, 3.5, 0.0, 1.0]])
    assert segment_blocked(np.array([0.0, 3.0, 0.5]), np.array([5.0, 3.0, 0.5]), low)
    assert not segment_blocked(np.array([0.0, 3.0, 2.0]), np.array([5.0, 3.0, 1.5]), low)  # over a parterre


def test_default_room_links():
    ref = RoomReference(RoomConfig())
    assert not ref.tables.ap_ris_blocked  # the AP-RIS line only touches a pillar's corner
    geo = ref.geometry
    # Behind the pillar at x [1, 2], y [1.5, 2.5], seen from the AP at the origin.
    assert ref.tables.blocked_ap[geo.cell_of(2.95, 4.05)]
    assert not ref.tables.blocked_ap[geo.cell_of(3.05, 0.55)]


def test_no_ris_gain_is_the_direct_link():
    config = RoomConfig(scheme="Without-RIS-NOMA")
    ref = RoomReference(config)
    for cell in np.flatnonzero(ref.geometry.free.reshape(-1))[::97]:
        g = ref.tables.gains(np.array([cell]), np.zeros(config.n_sub, int), config.n_phases)[0]
        assert g == pytest.approx(abs(ref.tables.direct[cell]) ** 2 + ref.tables.nlos_direct[cell], rel=1e-12)


def test_optimal_order_beats_fixed_and_random():
    config = RoomConfig()
    ref = RoomReference(config)
    rng = np.random.default_rng(3)
    free = np.flatnonzero(ref.geometry.free.reshape(-1))
    for _ in range(50):
        cells = rng.choice(free, 3, replace=False)
        phases, levels = rng.integers(0, 8, 4), rng.integers(0, 4, 3)
        best = ref.evaluate_cells(cells, phases, levels, "optimal").sum_rate
        assert best >= ref.evaluate_cells(cells, phases, levels, "fixed").sum_rate - 1e-12
        assert best >= ref.evaluate_cells(cells, phases, levels, "random", rng).sum_rate - 1e-12
        for perm in itertools.permutations(range(3)):
            assert best >= ref.evaluate_cells(cells, phases, levels, list(perm)).sum_rate - 1e-12


def test_noma_decoding_constraint_and_oma_formula():
    gains, powers, noise = np.array([1e-6, 2e-8, 5e-8]), np.array([0.005, 0.003, 0.002]), 1e-8
    order = np.array([1, 2, 0])
    rates = noma_rates(gains, powers, order, noise)
    # Robot 1 is decoded first by everyone: the weakest G among {1, 2, 0} limits it.
    g = min(gains)
    assert rates[1] == pytest.approx(np.log2(1 + g * powers[1] / (g * (powers[2] + powers[0]) + noise)))
    assert rates[0] == pytest.approx(np.log2(1 + gains[0] * powers[0] / noise))
    np.testing.assert_allclose(oma_rates(gains, 0.01, noise), np.log2(1 + 0.01 * gains / noise) / 3)
    np.testing.assert_allclose(powers_from_levels(np.array([3, 2, 0]), 0.01), [0.005, 0.00375, 0.00125])
    assert permutations(3).shape == (6, 3)


def test_one_bit_phases_take_two_values():
    config = RoomConfig(scheme="RIS-NOMA-1bit")
    model = RoomModel(config)
    assert config.n_phases == 2 and config.nvec[: config.n_sub] == (2,) * config.n_sub
    np.testing.assert_allclose(torch.view_as_real(model.phasors).numpy(), [[1, 0], [-1, 0]], atol=1e-12)


def test_sampled_model_averages_to_the_mean_model():
    config = RoomConfig(fading="sampled")
    model = RoomModel(config)
    cells = torch.tensor([[model.geometry.cell_of(x, y) for x, y in EXAMPLE["positions"]]]).repeat(20000, 1)
    phases = torch.tensor([EXAMPLE["phases"]]).repeat(20000, 1)
    g = model.gains(cells, phases, torch.Generator().manual_seed(0))
    mean = model.gains(cells[:1], phases[:1])
    np.testing.assert_allclose(g.mean(0).numpy(), mean[0].numpy(), rtol=0.05)
