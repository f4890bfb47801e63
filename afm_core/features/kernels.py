"""The per-sample arithmetic of the featurizer: compiled, one pass, no Python per period.

At 250 MS/s and 166 kHz there are 166 000 periods a second of about 1506 samples each.
Every sample is copied once into the ring (:func:`copy_counts`) and added once into a
prefix sum (:func:`prefix_sums`); :func:`period_scalars` then works per phase bin of each
period, and only the thinned windows touch the samples again. Single-threaded on
purpose: the services are separate processes on a 2-core machine, and a thread pool in
each only fights the others for the cores.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from scipy.signal import savgol_coeffs


@nb.njit(cache=True, nogil=True)
def prefix_sums(x, out):
    """out[0] = 0, out[i + 1] = x[0] + ... + x[i]: int64, exact for int16 counts."""
    acc = 0
    out[0] = 0
    for i in range(x.shape[0]):
        acc += x[i]
        out[i + 1] = acc


@nb.njit(cache=True, nogil=True)
def period_scalars(cs, bounds, n_bins, harm_re, harm_im, amp, low, mean, harm):
    """Scalars of periods k = 0..P-1 spanning [bounds[k], bounds[k+1]) of the samples.

    cs: int64 prefix sums of the int16 ADC counts (see prefix_sums), so any run of
    samples sums in O(1); results are in counts (the caller scales them). bounds:
    float64[P + 1], fractional sample positions of drive phase 0. Sample i of period k
    has phase fraction (i - bounds[k]) / (bounds[k+1] - bounds[k]) and is averaged into
    one of n_bins phase bins (a boxcar that also averages the noise). From the bin
    means: amp[k] = (max - min) / 2, low[k] = min; mean[k] is the mean of the samples;
    harm[k, j] = |sum_b means[b] (harm_re + i harm_im)[b, j]| (see harmonic_matrix).

    The per-sample work is the prefix sum: one integer add a sample, exact. Everything
    here is per bin. (A BLAS call for the harmonics would cost more than this whole
    kernel: BLAS worker threads spin on the cores the pipeline needs.)
    """
    n_h = harm_re.shape[1]
    means = np.empty(n_bins)
    for k in range(bounds.shape[0] - 1):
        b0 = bounds[k]
        width = (bounds[k + 1] - b0) / n_bins
        hi = -np.inf
        lo = np.inf
        i0 = math.ceil(b0)
        start = i0
        for b in range(n_bins):
            # the samples whose phase falls in bin b: a contiguous run
            stop = math.ceil(b0 + (b + 1) * width)
            v = (cs[stop] - cs[start]) / (stop - start) if stop > start else 0.0
            means[b] = v
            hi = max(hi, v)
            lo = min(lo, v)
            start = stop
        amp[k] = 0.5 * (hi - lo)
        low[k] = lo
        mean[k] = (cs[start] - cs[i0]) / max(start - i0, 1)
        for j in range(n_h):
            re = 0.0
            im = 0.0
            for b in range(n_bins):
                re += means[b] * harm_re[b, j]
                im += means[b] * harm_im[b, j]
            harm[k, j] = math.sqrt(re * re + im * im)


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
    interpolated linearly: the same result as filtering the whole period first.
    """
    half = smooth.shape[0] // 2
    for w in range(b0s.shape[0]):
        b0 = b0s[w]
        step = (b1s[w] - b0) / n
        for j in range(n):
            pos = b0 + j * step
            i = math.floor(pos)
            fr = pos - i
            u0 = 0.0
            u1 = 0.0
            d0 = 0.0
            d1 = 0.0
            # np.convolve flips the kernel: tap t multiplies x[i + half - t]
            for t in range(smooth.shape[0]):
                a = float(x[i + half - t])
                b = float(x[i + 1 + half - t])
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
