"""Mode flags: calibrated detectors of modes 2 and 3, from the QRNN's hidden states and,
beside them, from the baselines every flag is judged against.

A *source* turns windows into a few features; a *probe* (an L2-regularised logistic
regression on standardised features, classes weighted to balance) turns features into
the probability that a mode is active; its threshold is the one that maximises F1 on the
calibration data. Everything is fitted on calibration data alone and stored in the
manifest, so inference needs nothing but the manifest.

Sources (features of one window, or of k consecutive periods of one condition). The
QRNN's units are those of every layer (index = layer * m + unit):

- ``qrnn``: the hidden units' response at each mode's internal-resonance harmonic: log
  amplitude of the 6th and 17th harmonic of every unit's c_t over the window (a DFT over
  the period, like the baseline's, but of the network's states instead of the signal);
  over k windows (state carried) the complex coefficients are averaged first;
- ``qrnn_mean``: mean |c_t| over the window of every unit (the paper's Fig. 6
  quantity), averaged over the k windows;
- ``qrnn_unit``: the one unit whose mean |c_t| has the best calibration AUC (the
  paper's by-eye selection, made automatic);
- ``harmonic``: log amplitudes of the 6th and 17th harmonics of u and of u-dot in one
  period (a DFT); over k periods the complex coefficients are averaged first (coherent
  averaging, the baseline's best use of k periods);
- ``ptp``: log peak-to-peak of u, a control: it sees contact and amplitude, not modes,
  and a flag that does no better than it is not a mode detector.

Why ``qrnn`` reads harmonics of the states: a probe on mean |c_t| learnt where on the
frequency axis the training geometries' modes switch on, and did not carry mode 3 to
dataset2 (held-out AUC 0.4-0.8); the units' 17th-harmonic response did (0.95).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from scipy.optimize import minimize

MODES = (2, 3)
SOURCES = ("qrnn", "qrnn_mean", "qrnn_unit", "harmonic", "ptp")
HARMONICS = (6, 17)
#: L2 penalty on standardised coefficients (per sample: lambda / n)
L2 = 1.0


# --- features --------------------------------------------------------------------------


def harmonic_coefficients(x: np.ndarray) -> np.ndarray:
    """complex128 (..., 4): DFT of u and u-dot at harmonics 6 and 17 of windows x
    (..., N, 2) that start at drive phase 0 and span one period."""
    c = _dft(x)  # (..., 2 channels, 2 orders)
    return c.reshape(*c.shape[:-2], 4)


def _dft(x: np.ndarray) -> np.ndarray:
    """complex64 (..., C, len(HARMONICS)): amplitudes at HARMONICS of x (..., N, C).

    Two real matrix products against cosine and sine tables: 30x faster than a complex
    einsum on (32, 300, 192) cells, and equal to it within float32 rounding."""
    n = x.shape[-2]
    cos, sin = _bases(n)
    xt = np.swapaxes(np.asarray(x, np.float32), -1, -2)  # (..., C, N)
    return (xt @ cos - 1j * (xt @ sin)).astype(np.complex64)


@lru_cache(maxsize=8)
def _bases(n: int) -> tuple[np.ndarray, np.ndarray]:
    theta = 2 * np.pi * np.outer(np.arange(n), HARMONICS) / n
    return (np.cos(theta) * 2 / n).astype(np.float32), (np.sin(theta) * 2 / n).astype(np.float32)


def cell_coefficients(cells: np.ndarray) -> np.ndarray:
    """complex (..., 2 m): every unit's c_t at harmonics 6 and 17, order-major."""
    c = _dft(cells)  # (..., m, 2)
    return np.swapaxes(c, -1, -2).reshape(*c.shape[:-2], -1)


def harmonic_features(coefficients: np.ndarray) -> np.ndarray:
    """log10 amplitudes (..., 4) from complex coefficients (..., 4)."""
    return np.log10(np.abs(coefficients) + 1e-30)


def period_features(arrays: dict[str, np.ndarray], orders: list[int]) -> np.ndarray:
    """float64[P, 4]: the ``harmonic`` source's features of each period from the
    featurizer's scalars (``periods``: amplitudes of u at ``orders`` of the drive) rather
    than a window's DFT: log10 amplitude of u at HARMONICS, then of u-dot (nm/s: 2 pi f n
    times u's, as the windows' derivative channel has it)."""
    try:
        cols = [orders.index(n) for n in HARMONICS]
    except ValueError:
        raise ValueError(f"periods without harmonics 6 and 17 (orders {orders})") from None
    u = arrays["harmonics_nm"][:, cols].astype(np.float64)
    f = arrays["drive_frequency_hz"].astype(np.float64)[:, None]
    rate = u * (2 * np.pi * f * np.asarray(HARMONICS, dtype=np.float64))
    return harmonic_features(np.concatenate([u, rate], axis=1))


def ptp_features(x: np.ndarray) -> np.ndarray:
    """log10 peak-to-peak of u, (..., 1)."""
    return np.log10(np.ptp(x[..., 0], axis=-1) + 1e-30)[..., None]


def qrnn_features(cells: np.ndarray) -> np.ndarray:
    """Mean |c_t| per unit, (..., m), of cells (..., N, m)."""
    return np.abs(cells).mean(axis=-2)


def window_features(x: np.ndarray, cells: np.ndarray) -> dict[str, np.ndarray]:
    """The features of every source for windows x (B, N, 2) and their cells (B, N, m)
    (``Step.cells``: every layer's units); ``qrnn_unit`` reads ``qrnn_mean``."""
    return {
        "qrnn": harmonic_features(cell_coefficients(cells)),
        "qrnn_mean": qrnn_features(cells),
        "harmonic": harmonic_features(harmonic_coefficients(x)),
        "ptp": ptp_features(x),
    }


def run_features(x: np.ndarray, cells: np.ndarray) -> dict[str, np.ndarray]:
    """Features of R runs of k consecutive periods: x (R, k, N, 2), cells (R, k, N, m)
    (computed with the state carried along each run). (R, F) per source."""
    return {
        "qrnn": harmonic_features(cell_coefficients(cells).mean(axis=1)),
        "qrnn_mean": qrnn_features(cells).mean(axis=1),
        "harmonic": harmonic_features(harmonic_coefficients(x).mean(axis=1)),
        "ptp": ptp_features(x).mean(axis=1),
    }


# --- metrics ---------------------------------------------------------------------------


def auc(score: np.ndarray, label: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney, ties counted half); nan without both
    classes."""
    label = np.asarray(label, bool)
    pos, neg = int(label.sum()), int((~label).sum())
    if pos == 0 or neg == 0:
        return float("nan")
    order = np.argsort(score, kind="mergesort")
    ranks = np.empty(len(score))
    s = np.asarray(score)[order]
    i = 0
    while i < len(s):  # average ranks of ties
        j = i
        while j + 1 < len(s) and s[j + 1] == s[i]:
            j += 1
        ranks[order[i : j + 1]] = (i + j) / 2 + 1
        i = j + 1
    return float((ranks[label].sum() - pos * (pos + 1) / 2) / (pos * neg))


def f1(pred: np.ndarray, label: np.ndarray) -> float:
    pred, label = np.asarray(pred, bool), np.asarray(label, bool)
    tp = int(np.sum(pred & label))
    denom = int(pred.sum() + label.sum())
    return 2 * tp / denom if denom else float("nan")


def scores(prob: np.ndarray, flag: np.ndarray, label: np.ndarray) -> dict[str, float]:
    label = np.asarray(label, bool)
    return {
        "f1": f1(flag, label),
        "auc": auc(prob, label),
        "positives": int(label.sum()),
        "n": int(label.size),
        "f1_all_positive": f1(np.ones_like(label), label),
    }


# --- the probe -------------------------------------------------------------------------


@dataclass
class Probe:
    """p = sigmoid(w . (f[columns] - mean) / std + b); flag = p >= threshold."""

    source: str
    columns: list[int] | None
    mean: np.ndarray
    std: np.ndarray
    coef: np.ndarray
    intercept: float
    threshold: float
    calibration: dict[str, Any] = field(default_factory=dict)

    def _select(self, features: dict[str, np.ndarray]) -> np.ndarray:
        f = features["qrnn_mean" if self.source == "qrnn_unit" else self.source]
        return f if self.columns is None else f[..., self.columns]

    def probability(self, features: dict[str, np.ndarray]) -> np.ndarray:
        z = (self._select(features) - self.mean) / self.std @ self.coef + self.intercept
        return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))

    def flag(self, prob: np.ndarray) -> np.ndarray:
        return prob >= self.threshold

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "columns": self.columns,
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "coef": self.coef.tolist(),
            "intercept": self.intercept,
            "threshold": self.threshold,
            "calibration": self.calibration,
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Probe:
        return Probe(
            d["source"],
            d["columns"],
            np.asarray(d["mean"]),
            np.asarray(d["std"]),
            np.asarray(d["coef"]),
            float(d["intercept"]),
            float(d["threshold"]),
            d.get("calibration", {}),
        )


def _logistic(f: np.ndarray, label: np.ndarray, l2: float) -> tuple[np.ndarray, float]:
    n, d = f.shape
    pos = max(int(label.sum()), 1)
    neg = max(n - int(label.sum()), 1)
    weight = np.where(label, n / (2 * pos), n / (2 * neg))
    y = label.astype(float)

    def loss(theta: np.ndarray) -> tuple[float, np.ndarray]:
        w, b = theta[:d], theta[d]
        z = f @ w + b
        p = 1 / (1 + np.exp(-np.clip(z, -50, 50)))
        ll = weight * (np.logaddexp(0, z) - y * z)
        g = weight * (p - y)
        return (ll.sum() + 0.5 * l2 * w @ w) / n, np.r_[f.T @ g + l2 * w, g.sum()] / n

    res = minimize(loss, np.zeros(d + 1), jac=True, method="L-BFGS-B")
    return res.x[:d], float(res.x[d])


def best_threshold(prob: np.ndarray, label: np.ndarray) -> float:
    """The probability threshold with the highest F1 on (prob, label); among ties the
    midpoint to the next lower probability, so that the threshold is not on a sample."""
    order = np.sort(np.unique(prob))[::-1]
    best, best_t = -1.0, 0.5
    for i, t in enumerate(order):
        score = f1(prob >= t, label)
        if score > best:
            lower = order[i + 1] if i + 1 < len(order) else 0.0
            best, best_t = score, float((t + lower) / 2)
    return best_t


def fit_probe(
    source: str, features: dict[str, np.ndarray], label: np.ndarray, l2: float = L2
) -> Probe:
    """Fit one source's probe on calibration features and labels."""
    label = np.asarray(label, bool)
    if label.all() or not label.any():
        raise ValueError(
            f"calibration of {source} needs both classes "
            f"({int(label.sum())} of {label.size} positive)"
        )
    columns = None
    f = features["qrnn_mean" if source == "qrnn_unit" else source]
    if source == "qrnn_unit":
        a = np.array([auc(f[:, j], label) for j in range(f.shape[1])])
        columns = [int(np.nanargmax(np.abs(a - 0.5)))]
        f = f[:, columns]
    mean, std = f.mean(axis=0), f.std(axis=0) + 1e-12
    coef, b = _logistic((f - mean) / std, label, l2)
    probe = Probe(source, columns, mean, std, coef, b, 0.5)
    prob = probe.probability(features)
    probe.threshold = best_threshold(prob, label)
    probe.calibration = scores(prob, probe.flag(prob), label)
    return probe


# --- a model's flags -------------------------------------------------------------------


@dataclass
class FlagSet:
    """Probes per mode and source, the source each mode alerts from by default, and the
    rule the labels followed."""

    probes: dict[int, dict[str, Probe]]
    default_source: dict[int, str]
    rule: str
    k_periods: int = 1
    calibration_data: str = ""

    def probabilities(self, features: dict[str, np.ndarray]) -> dict[int, dict[str, np.ndarray]]:
        return {
            m: {s: p.probability(features) for s, p in probes.items()}
            for m, probes in self.probes.items()
        }

    def flags(self, probs: dict[int, dict[str, np.ndarray]]) -> dict[int, dict[str, np.ndarray]]:
        return {
            m: {s: self.probes[m][s].flag(p) for s, p in by_source.items()}
            for m, by_source in probs.items()
        }

    def selected_units(self, mode: int, count: int = 4) -> list[int]:
        """Units (layer * m + unit) that matter most for a mode: the single best unit,
        then those with the largest standardised weights in the qrnn probe."""
        units: list[int] = []
        if "qrnn_unit" in self.probes[mode]:
            units += self.probes[mode]["qrnn_unit"].columns or []
        if "qrnn" in self.probes[mode]:
            w = np.abs(self.probes[mode]["qrnn"].coef)
            per_unit = w.reshape(len(HARMONICS), -1).max(axis=0)  # order-major
            units += [int(u) for u in np.argsort(-per_unit) if int(u) not in units]
        return units[:count]

    def to_dict(self) -> dict[str, Any]:
        return {
            "rule": self.rule,
            "k_periods": self.k_periods,
            "calibration_data": self.calibration_data,
            "default_source": {str(m): s for m, s in self.default_source.items()},
            "probes": {
                str(m): {s: p.to_dict() for s, p in by_source.items()}
                for m, by_source in self.probes.items()
            },
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> FlagSet:
        return FlagSet(
            probes={
                int(m): {s: Probe.from_dict(p) for s, p in by_source.items()}
                for m, by_source in d["probes"].items()
            },
            default_source={int(m): s for m, s in d["default_source"].items()},
            rule=d["rule"],
            k_periods=int(d.get("k_periods", 1)),
            calibration_data=d.get("calibration_data", ""),
        )


def calibrate(
    features: dict[str, np.ndarray],
    active: np.ndarray,
    rule: str,
    sources: tuple[str, ...] = SOURCES,
    k_periods: int = 1,
    calibration_data: str = "",
) -> FlagSet:
    """Probes for modes 2 and 3 (active: bool (M, 2)) from every source. The default
    source is the QRNN probe until an evaluation says which is better (see afm eval)."""
    probes = {
        m: {s: fit_probe(s, features, active[:, i]) for s in sources} for i, m in enumerate(MODES)
    }
    return FlagSet(probes, {m: "qrnn" for m in MODES}, rule, k_periods, calibration_data)
