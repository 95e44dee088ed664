"""The replay's rate limiter: MinSize and SampleToInsertRatio bounds, never blocking inserts."""

from __future__ import annotations

import pytest

from risnoma.replay.limiter import RateLimiter


@pytest.mark.parametrize("min_size", [1, 10, 1000])
def test_min_size(min_size: int) -> None:
    lim = RateLimiter(min_size=min_size, samples_per_insert=1e9, error_buffer=1e9)
    lim.insert(min_size)
    assert not lim.can_sample(1, size=min_size - 1)
    assert lim.can_sample(1, size=min_size)


def test_empty_buffer_never_samples() -> None:
    lim = RateLimiter(min_size=0, samples_per_insert=8.0, error_buffer=100)
    assert not lim.can_sample(1, size=0)


@pytest.mark.parametrize("spi,buffer", [(8.0, 100.0), (1.0, 0.0), (0.5, 32.0)])
def test_ratio_upper_bound(spi: float, buffer: float) -> None:
    lim = RateLimiter(min_size=1, samples_per_insert=spi, error_buffer=buffer)
    lim.insert(100)
    allowed = spi * 100 + buffer
    n = 4
    while lim.can_sample(n, size=100):
        lim.sampled(n)
    assert lim.samples <= allowed < lim.samples + n
    assert lim.ratio_ok
    lim.insert(10)  # inserts are never refused and open room for more samples
    assert lim.can_sample(n, size=110) == (lim.samples + n <= spi * 110 + buffer)


def test_ratio_reported_outside_bounds() -> None:
    lim = RateLimiter(min_size=1, samples_per_insert=8.0, error_buffer=10.0)
    lim.insert(100)
    assert lim.ratio == 0.0 and not lim.ratio_ok  # learners far slower than 8 per insert: below the band
    lim.sampled(795)
    assert lim.ratio == pytest.approx(7.95) and lim.ratio_ok  # within 8 +- 0.1
    assert RateLimiter(1, 8.0, 10.0).ratio_ok  # nothing inserted, nothing sampled


def test_state_round_trip() -> None:
    lim = RateLimiter(min_size=1, samples_per_insert=2.0, error_buffer=0.0)
    lim.insert(7)
    lim.sampled(5)
    other = RateLimiter(min_size=1, samples_per_insert=2.0, error_buffer=0.0)
    other.load_state(lim.state())
    assert (other.inserts, other.samples) == (7, 5)
