"""The per-sample arithmetic of the featurizer: compiled, one pass, no Python per period.

At 250 MS/s and 166 kHz there are 166 000 periods a second of about 1506 samples each.
Every sample is copied once into the ring (:func:`copy_counts`) and read once more into
the sum of its phase bin (:func:`bin_means`); the rest of :func:`period_scalars` works
per bin, and only the thinned windows touch the samples again. Single-threaded on
purpose: the services are separate processes on a 2-core machine, and a thread pool in
each only fights the others for the cores.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from scipy.signal import savgol_coeffs


@nb.njit(cache=True, nogil=True, inline="always")
def _max_min(row):
    """(max, min) of row in four independent chains (exact in any order): one chain of
    dependent compares, a bin after another, waited on each compare's latency."""
    n = row.shape[0]
    h0 = h1 = h2 = h3 = -np.inf
    l0 = l1 = l2 = l3 = np.inf
    for b in range(0, n - 3, 4):
        v0, v1, v2, v3 = row[b], row[b + 1], row[b + 2], row[b + 3]
        h0, h1, h2, h3 = max(h0, v0), max(h1, v1), max(h2, v2), max(h3, v3)
        l0, l1, l2, l3 = min(l0, v0), min(l1, v1), min(l2, v2), min(l3, v3)
    for b in range(n - n % 4, n):
        h0, l0 = max(h0, row[b]), min(l0, row[b])
    return max(max(h0, h1), max(h2, h3)), min(min(l0, l1), min(l2, l3))


@nb.njit(cache=True, nogil=True)
def bin_means(x, bounds, n_bins, scale, means, amp, low, mean):
    """Phase-bin means of periods k = 0..P-1 spanning [bounds[k], bounds[k+1]) of x.

    x: the int16 ADC counts; bounds: float64[P + 1], fractional sample positions of
    drive phase 0. Sample i of period k has phase fraction (i - bounds[k]) /
    (bounds[k+1] - bounds[k]) and is averaged into one of n_bins phase bins (a boxcar
    that also averages the noise): bin b holds samples ceil(b0 + b w) .. ceil(b0 + (b+1)
    w) - 1, w = (bounds[k+1] - b0) / n_bins; an empty bin's mean is 0. Writes
    means[k, b] in counts, and in counts times ``scale`` (np.float32, nm a count):
    amp[k] = (max - min) / 2 and low[k] = min of the bin means, mean[k] the mean of the
    period's samples.

    Each sample of the periods is read once, straight from x, and summed exactly in
    integers (no prefix sum over the buffer is written). A bin holds floor(w) or
    floor(w) + 1 samples: a loop of floor(w), the same for every bin of a period (so
    its exit is predicted), plus the one more sample where the bin has it, added
    without a branch. (Rounding in b0 + b w can move an edge by a sample where w is
    within ~1e-10 of a whole number: those bins take a plain loop.)
    """
    n = x.shape[0]
    edge = np.empty(n_bins + 1, np.int64)
    sums = np.empty(n_bins, np.int64)
    for k in range(bounds.shape[0] - 1):
        b0 = bounds[k]
        width = (bounds[k + 1] - b0) / n_bins
        for b in range(n_bins + 1):
            edge[b] = math.ceil(b0 + b * width)
        w = math.floor(width)
        if w >= 0 and edge[0] >= 0 and edge[n_bins] < n:
            for b in range(n_bins):
                m = edge[b + 1] - edge[b]
                acc = 0
                if m - w == 0 or m - w == 1:  # all but where rounding moves an edge
                    # unsigned indices: no negative-index wraparound per sample
                    st = np.uint64(edge[b])
                    for t in range(w):
                        acc += x[st + np.uint64(t)]
                    acc += x[st + np.uint64(w)] * np.int64(m - w)
                else:
                    for i in range(edge[b], edge[b + 1]):
                        acc += x[i]
                sums[b] = acc
        else:  # edges outside x or backwards: unreachable from the node
            for b in range(n_bins):
                acc = 0
                for i in range(max(edge[b], 0), min(edge[b + 1], n)):
                    acc += x[i]
                sums[b] = acc
        row = means[k]
        total = 0
        for b in range(n_bins):
            d = edge[b + 1] - edge[b]
            total += sums[b]
            row[b] = sums[b] / d if d > 0 else 0.0
        hi, lo = _max_min(row)
        amp[k] = np.float32(0.5 * (hi - lo)) * scale
        low[k] = np.float32(lo) * scale
        mean[k] = np.float32(total / max(edge[n_bins] - edge[0], 1)) * scale


@nb.njit(cache=True, nogil=True)
def _magnitudes(c, scale, out):
    """out[k, j] = |c[k, j] + i c[k, n + j]| (float32) times scale, n = out.shape[1]."""
    n_h = out.shape[1]
    for k in range(out.shape[0]):
        for j in range(n_h):
            re = c[k, j]
            im = c[k, n_h + j]
            out[k, j] = np.float32(math.sqrt(re * re + im * im)) * scale


# OpenBLAS computes a small product on the calling thread and hands a bigger one to its
# worker threads: here [900, 128] @ [128, 8] (m n k = 0.92 M) ran on one thread in
# 0.04 ms, and [1000, 128] @ [128, 8] went to the workers and took 0.25 to 8 ms, waiting
# for a core of this 2-core machine that the other services hold. So the products go in
# blocks of at most this m n k (256 periods of 128 bins and 4 harmonics; a 262144-sample
# chunk at 250 MS/s completes about 174).
_BLAS_ONE_THREAD = 1 << 18


def period_scalars(
    x: np.ndarray, bounds: np.ndarray, n_bins: int, basis: np.ndarray, scale: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """amplitude, minimum and mean (float32[P]) and harmonic amplitudes (float32[P, H])
    of the periods [bounds[k], bounds[k+1]) of the int16 counts x, in counts times
    ``scale``; basis: float64[n_bins, 2 H] of :func:`harmonic_basis`.

    The bins are :func:`bin_means`; the harmonics are one matrix product of the
    [P, n_bins] bin means with the basis (BLAS, on this thread: see _BLAS_ONE_THREAD).
    """
    p = bounds.shape[0] - 1
    s = np.float32(scale)
    means = np.empty((p, n_bins))
    amp = np.empty(p, np.float32)
    low = np.empty(p, np.float32)
    mean = np.empty(p, np.float32)
    bin_means(x, bounds, n_bins, s, means, amp, low, mean)
    rows = max(1, _BLAS_ONE_THREAD // (n_bins * basis.shape[1]))
    if p <= rows:
        c = means @ basis
    else:
        c = np.empty((p, basis.shape[1]))
        for i in range(0, p, rows):
            np.matmul(means[i : i + rows], basis, out=c[i : i + rows])
    harm = np.empty((p, basis.shape[1] // 2), np.float32)
    _magnitudes(c, s, harm)
    return amp, low, mean, harm


@nb.njit(cache=True, nogil=True)
def copy_counts(counts, out):
    """out[:] = counts; returns (min, max) of the counts, to check the ADC's range."""
    lo = counts[0]
    hi = counts[0]
    for i in range(counts.shape[0]):
        c = counts[i]
        lo = min(lo, c)
        hi = max(hi, c)
        out[i] = c
    return lo, hi


@nb.njit(cache=True, nogil=True)
def upward_crossings(x, level, hysteresis, armed, out):
    """Upward crossings of ``level`` with a Schmitt trigger of +-hysteresis.

    A crossing counts only after the signal has been below level - hysteresis (armed)
    and then rises above level + hysteresis; its position is where the straight line
    between the two samples around ``level`` crosses it. Returns (count written to out,
    armed state at the end) so a stream can continue in the next chunk.
    """
    n = 0
    lo = level - hysteresis
    hi = level + hysteresis
    last_below = -1
    for i in range(x.shape[0]):
        v = x[i]
        if v < level:
            last_below = i
        if v < lo:
            armed = True
        elif armed and v > hi:
            armed = False
            j = last_below
            if j >= 0 and j + 1 < x.shape[0] and n < out.shape[0]:
                a, b = x[j], x[j + 1]
                out[n] = j + (level - a) / (b - a) if b != a else j
                n += 1
    return n, armed


@nb.njit(cache=True, nogil=True)
def _sg_windows(x, b0s, b1s, n, smooth, deriv, scale, fs, out):
    """Savitzky-Golay u and du/dt at phases j/n of each period [b0s[w], b1s[w]) of x.

    The filters are evaluated only at the two samples around each point, then
    interpolated linearly: the same result as filtering the whole period first. Each
    window's samples are converted to float64 once, not once a tap.
    """
    taps = smooth.shape[0]
    half = taps // 2
    for w in range(b0s.shape[0]):
        b0 = b0s[w]
        step = (b1s[w] - b0) / n
        lo = math.floor(b0) - half  # the samples the window's taps reach
        seg = np.empty(math.floor(b0 + (n - 1) * step) + half + 2 - lo)
        for i in range(seg.shape[0]):
            seg[i] = x[lo + i]
        for j in range(n):
            pos = b0 + j * step
            i = math.floor(pos)
            fr = pos - i
            u0 = 0.0
            u1 = 0.0
            d0 = 0.0
            d1 = 0.0
            # np.convolve flips the kernel: tap t multiplies x[i + half - t]
            at = np.uint64(i + half - lo)  # unsigned: no negative-index wraparound
            for t in range(taps):
                k = at - np.uint64(t)
                a = seg[k]
                b = seg[k + np.uint64(1)]
                u0 += smooth[t] * a
                u1 += smooth[t] * b
                d0 += deriv[t] * a
                d1 += deriv[t] * b
            out[w, 0, j] = scale * (u0 + fr * (u1 - u0))
            out[w, 1, j] = scale * fs * (d0 + fr * (d1 - d0))


class Derivative:
    """Savitzky-Golay smoothing and first derivative at the sample rate.

    Order 5 over 31 samples: at 250 MS/s and 166 kHz (1506 samples a period) the
    derivative's error is 2.6e-5 of a 17th harmonic's and 7.5e-4 of a 30th's, and it
    passes 0.089 of the per-sample noise (a central difference passes 0.71).
    """

    def __init__(self, window: int = 31, order: int = 5) -> None:
        if window % 2 == 0 or window <= order:
            raise ValueError(f"savgol window must be odd and above the order, got {window}")
        self.window, self.order = window, order
        self.half = window // 2
        self._smooth = savgol_coeffs(window, order, deriv=0, use="conv")
        self._deriv = savgol_coeffs(window, order, deriv=1, use="conv")

    def describe(self) -> str:
        return (
            f"savgol(window={self.window}, order={self.order}) at the sample rate, "
            "then linear interpolation to the window's phases"
        )

    def windows(
        self, x: np.ndarray, b0: np.ndarray, b1: np.ndarray, n: int, fs: float, scale: float
    ) -> np.ndarray:
        """:meth:`window_at` for many periods at once, compiled: float32[W, 2, n]."""
        out = np.empty((len(b0), 2, n), dtype=np.float32)
        _sg_windows(
            x,
            np.asarray(b0, float),
            np.asarray(b1, float),
            n,
            self._smooth,
            self._deriv,
            scale,
            fs,
            out,
        )
        return out

    def window_at(
        self, x: np.ndarray, b0: float, b1: float, n: int, fs: float, scale: float = 1.0
    ) -> np.ndarray:
        """u and du/dt at phases j/n of the period [b0, b1) of x: float32[2, n], in the
        units of x times ``scale`` (nm and nm/s for counts times nm per count).

        The reference: it filters the whole period, then interpolates; :meth:`windows`
        (what the featurizer runs) is tested against it.

        x must hold ``half + 1`` samples before b0 and after b1.
        """
        i0 = math.floor(b0) - 1
        i1 = math.ceil(b1) + 1
        seg = x[i0 - self.half : i1 + self.half + 1].astype(np.float64) * scale
        u = np.convolve(seg, self._smooth, mode="valid")  # samples i0 .. i1
        du = np.convolve(seg, self._deriv, mode="valid") * fs
        pos = b0 + (b1 - b0) * np.arange(n) / n - i0
        grid = np.arange(u.shape[0])
        out = np.empty((2, n), dtype=np.float32)
        out[0] = np.interp(pos, grid, u)
        out[1] = np.interp(pos, grid, du)
        return out


def harmonic_basis(n_bins: int, orders: list[int]) -> np.ndarray:
    """float64[n_bins, 2 len(orders)]: real then imaginary parts of
    :func:`harmonic_matrix`, for :func:`period_scalars`."""
    m = harmonic_matrix(n_bins, orders)
    return np.ascontiguousarray(np.concatenate([m.real, m.imag], axis=1))


def harmonic_matrix(n_bins: int, orders: list[int]) -> np.ndarray:
    """complex128[n_bins, len(orders)]: bin means @ M = complex amplitude of each order.

    Includes the correction for the boxcar of each bin (sinc(n / n_bins)), so a pure
    cosine of amplitude A at order n gives |c| = A.
    """
    theta = 2 * np.pi * (np.arange(n_bins) + 0.5) / n_bins
    out = np.empty((n_bins, len(orders)), dtype=np.complex128)
    for j, n in enumerate(orders):
        if not 0 < 2 * n < n_bins:
            raise ValueError(f"harmonic order {n} needs more than {2 * n} bins, have {n_bins}")
        boxcar = np.sinc(n / n_bins)
        out[:, j] = 2.0 / n_bins * np.exp(-1j * n * theta) / boxcar
    return out
