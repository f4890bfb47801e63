"""The transforms between the featurizer's windows (u nm, u-dot nm/s) and what the
network reads and writes: the normalisation and the training target's input and
add-back. numpy only: the live predictor needs them, and neither torch nor the
simulator (training and evaluation build their windows in :mod:`afm_core.model.data`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def fundamental(x: np.ndarray) -> np.ndarray:
    """The mean plus the drive-frequency sine and cosine fitted to each window, per
    channel: float32 like x [M, N, 2]. Windows start at drive phase 0 and span one period,
    so the fit is three projections, and it repeats unchanged into the next period.

    Subtracting it leaves the "warping" the paper talks about: the higher harmonics the
    modes put there, which a loss on the raw signal lets a forecaster ignore.
    """
    n = x.shape[1]
    theta = 2 * np.pi * np.arange(n) / n
    c, s = np.cos(theta)[None, :, None], np.sin(theta)[None, :, None]
    mean = x.mean(axis=1, keepdims=True)
    a = 2 * (x * c).mean(axis=1, keepdims=True)
    b = 2 * (x * s).mean(axis=1, keepdims=True)
    return (mean + a * c + b * s).astype(np.float32)


TARGETS = ("raw", "residual", "delta")


def target_io(x: np.ndarray, target: str, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(network input, what to add back to its output) for windows x [M, N, 2] under a
    training target: raw (nothing), residual (the window's fitted fundamental, taken out
    of the input and added back), delta (this period's first ``horizon`` points)."""
    if target == "raw":
        return x, np.zeros((x.shape[0], horizon, x.shape[2]), np.float32)
    if target == "residual":
        fit = fundamental(x)
        return x - fit, fit[:, :horizon]
    if target == "delta":  # the change from this period to the next: persistence is 0
        return x, x[:, :horizon]
    raise ValueError(f"target must be one of {', '.join(TARGETS)}, got {target!r}")


@dataclass(frozen=True)
class Normalisation:
    """Per-channel scale (and offset of u) the model sees: (x - offset) / scale."""

    offset: tuple[float, float]
    scale: tuple[float, float]

    @staticmethod
    def fit(x: np.ndarray) -> Normalisation:
        mean = x.reshape(-1, 2).mean(axis=0)
        std = x.reshape(-1, 2).std(axis=0)
        return Normalisation((float(mean[0]), 0.0), (float(std[0]), float(std[1])))

    def apply(self, x: np.ndarray) -> np.ndarray:
        return (
            (x - np.asarray(self.offset, np.float32)) / np.asarray(self.scale, np.float32)
        ).astype(np.float32)

    def to_dict(self) -> dict:
        return {"offset": list(self.offset), "scale": list(self.scale)}
