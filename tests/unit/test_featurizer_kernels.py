"""The featurizer's per-period scalars against plain numpy: bin means by phase, then a DFT."""

from __future__ import annotations

import math

import numpy as np
import pytest

from afm_core.features.kernels import (
    _BLAS_ONE_THREAD,
    harmonic_basis,
    harmonic_matrix,
    period_scalars,
)

ORDERS = [1, 2, 6, 17]
SCALE = 0.0024  # nm a count


def signal(n: int, bounds: np.ndarray, seed: int = 0) -> np.ndarray:
    """int16 counts: harmonics of the drive, phase 0 at each bound, plus noise."""
    i = np.arange(n, dtype=np.float64)
    k = np.clip(np.searchsorted(bounds, i, side="right") - 1, 0, bounds.size - 2)
    theta = 2 * np.pi * (i - bounds[k]) / (bounds[k + 1] - bounds[k])
    u = 6000 * np.cos(theta) + 800 * np.cos(2 * theta + 0.3)
    u += 120 * np.cos(6 * theta + 1.0) + 40 * np.cos(17 * theta + 2.0)
    u += np.random.default_rng(seed).normal(0, 30, n)
    return np.round(u).astype(np.int16)


def by_phase(x, bounds, n_bins, orders, scale):
    """Each sample into the phase bin floor(n_bins (i - b0) / (b1 - b0)), the bins' means,
    and the harmonics from their DFT (bin centres' half-bin shift: no change to the
    amplitude; each bin's boxcar, sinc(n / n_bins), divided out)."""
    p = bounds.size - 1
    amp, low, mean = (np.empty(p) for _ in range(3))
    harm = np.empty((p, len(orders)))
    for k in range(p):
        b0, b1 = bounds[k], bounds[k + 1]
        i = np.arange(math.ceil(b0), math.ceil(b1))
        b = np.floor((i - b0) / (b1 - b0) * n_bins).astype(int)
        sums = np.bincount(b, weights=x[i].astype(np.float64), minlength=n_bins)
        counts = np.bincount(b, minlength=n_bins)
        means = np.where(counts > 0, sums / np.maximum(counts, 1), 0.0)
        amp[k] = (means.max() - means.min()) / 2
        low[k] = means.min()
        mean[k] = x[i].mean()
        spectrum = np.fft.fft(means)
        for j, n in enumerate(orders):
            harm[k, j] = abs(spectrum[n]) * 2 / n_bins / np.sinc(n / n_bins)
    return [a * scale for a in (amp, low, mean, harm)]


def by_edges(x, bounds, n_bins, scale):
    """amp, low, mean exactly as the kernel defines them: bin b of a period holds samples
    ceil(b0 + b w) .. ceil(b0 + (b + 1) w) - 1, w = (b1 - b0) / n_bins; float32 results
    scaled in float32."""
    s = np.float32(scale)
    out = np.empty((3, bounds.size - 1), np.float32)
    for k in range(bounds.size - 1):
        b0 = bounds[k]
        edge = np.ceil(b0 + np.arange(n_bins + 1) * ((bounds[k + 1] - b0) / n_bins))
        edge = edge.astype(np.int64)
        cs = np.concatenate([[0], np.cumsum(x[edge[0] : edge[-1]], dtype=np.int64)])
        sums = cs[edge[1:] - edge[0]] - cs[edge[:-1] - edge[0]]
        d = np.diff(edge)
        means = np.where(d > 0, sums / np.maximum(d, 1), 0.0)
        out[0, k] = np.float32(0.5 * (means.max() - means.min())) * s
        out[1, k] = np.float32(means.min()) * s
        out[2, k] = np.float32(cs[-1] / max(edge[-1] - edge[0], 1)) * s
    return out


def check(x, bounds, n_bins, orders):
    amp, low, mean, harm = period_scalars(x, bounds, n_bins, harmonic_basis(n_bins, orders), SCALE)
    assert amp.dtype == low.dtype == mean.dtype == harm.dtype == np.float32
    assert harm.shape == (bounds.size - 1, len(orders))
    ref = by_phase(x, bounds, n_bins, orders, SCALE)
    for got, want in zip((amp, low, mean), ref[:3], strict=True):
        np.testing.assert_allclose(got, want, rtol=2e-6, atol=1e-6)
    np.testing.assert_allclose(harm, ref[3], rtol=2e-6, atol=2e-6 * ref[3].max())
    exact = by_edges(x, bounds, n_bins, SCALE)
    np.testing.assert_array_equal(np.stack([amp, low, mean]), exact)
    return amp, low, mean, harm


def test_scalars_equal_bin_means_by_phase_then_a_dft() -> None:
    # a chirp: every period a different, fractional length (bins of 11 and 12 samples)
    lengths = 1506.02 + 3.0 * np.sin(np.arange(60) / 5.0)
    bounds = 40.37 + np.concatenate([[0.0], np.cumsum(lengths)])
    x = signal(int(bounds[-1]) + 64, bounds)
    harm = check(x, bounds, 128, ORDERS)[3]
    # and they are the signal's: 6000 counts at the drive ... 40 at the 17th harmonic
    for j, a in enumerate([6000, 800, 120, 40]):
        assert np.median(harm[:, j]) == pytest.approx(a * SCALE, rel=0.02)


@pytest.mark.parametrize(
    ("length", "n_bins", "orders"),
    [
        (9.3, 16, [1, 2, 5]),  # under one sample a bin: empty bins have mean 0
        (100.7, 16, [1, 2, 5]),  # 6 or 7 samples a bin
        (650.45, 16, [1, 2, 5]),  # 40 or 41 samples a bin
        (1506.02, 17, [1, 2, 6]),  # a bin count that is no multiple of 4
    ],
)
def test_short_and_long_bins(length, n_bins, orders) -> None:
    bounds = 30.6 + length * np.arange(41)
    x = signal(int(bounds[-1]) + 64, bounds, seed=1)
    check(x, bounds, n_bins, orders)


def test_edges_that_rounding_moves_by_a_sample() -> None:
    # 12 samples a bin, but b0 + b w lands a rounding error either side of whole samples
    b0, length = 261781.0, 1536.0 + 1e-10
    bounds = b0 + length * np.arange(4)
    edge = np.ceil(b0 + np.arange(129) * ((bounds[1] - b0) / 128))
    assert set(np.diff(edge)) == {11.0, 12.0, 13.0}  # the paths besides w and w + 1
    x = signal(int(bounds[-1]) + 64, bounds, seed=2)
    amp, low, mean, _ = period_scalars(x, bounds, 128, harmonic_basis(128, ORDERS), SCALE)
    np.testing.assert_array_equal(np.stack([amp, low, mean]), by_edges(x, bounds, 128, SCALE))


def test_many_periods_go_to_blas_in_blocks() -> None:
    rows = _BLAS_ONE_THREAD // (128 * 2 * len(ORDERS))
    bounds = 20.5 + 1506.02 * np.arange(2 * rows + 30)  # three blocks
    x = signal(int(bounds[-1]) + 64, bounds, seed=3)
    harm = check(x, bounds, 128, ORDERS)[3]
    basis = harmonic_basis(128, ORDERS)
    part = period_scalars(x, bounds[rows - 5 : rows + 6], 128, basis, SCALE)[3]
    np.testing.assert_allclose(part, harm[rows - 5 : rows + 5], rtol=1e-6)


def test_harmonic_basis_is_the_harmonic_matrix() -> None:
    m, b = harmonic_matrix(128, ORDERS), harmonic_basis(128, ORDERS)
    assert b.shape == (128, 8) and b.flags.c_contiguous
    np.testing.assert_array_equal(b[:, :4] + 1j * b[:, 4:], m)
