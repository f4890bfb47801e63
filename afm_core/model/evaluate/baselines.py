"""The controls beside every QRNN source: its untrained twin (the same architecture and
probe, random weights) and the strongest classical detector given the same periods (a
regularised logistic regression on harmonics 1-30 of u over the same k periods). The
matched filter, the DFT at harmonics 6 and 17, is the ``harmonic`` source of
:mod:`afm_core.model.flags`."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch

from afm_core.model.predictor import Predictor
from afm_core.model.qrnn import QRNN, QRNNConfig

#: the harmonics of u the logistic baseline reads
LOGISTIC_HARMONICS = tuple(range(1, 31))


def untrained_twin(pred: Predictor, seed: int = 0) -> Predictor:
    """A randomly initialised QRNN of ``pred``'s shape (its manifest's ``model``), seeded,
    behind the same manifest: the same transforms, normalisation and probe."""
    cfg = QRNNConfig(**pred.manifest["model"])
    gen = torch.random.fork_rng(devices=[])
    with gen:
        torch.manual_seed(seed)
        model = QRNN(cfg).eval()
    return Predictor(model, pred.manifest)


@lru_cache(maxsize=4)
def _bases(n: int) -> tuple[np.ndarray, np.ndarray]:
    theta = 2 * np.pi * np.outer(np.arange(n), LOGISTIC_HARMONICS) / n
    return (np.cos(theta) * 2 / n).astype(np.float32), (np.sin(theta) * 2 / n).astype(np.float32)


def logistic_features(runs: np.ndarray) -> np.ndarray:
    """(R, 30): log10 amplitudes of harmonics 1-30 of u over the k periods of each run
    (R, k, N, 2), complex coefficients averaged over the periods first (as the matched
    filter averages)."""
    u = np.asarray(runs[..., 0], np.float32)  # (R, k, N)
    cos, sin = _bases(u.shape[-1])
    c = (u @ cos - 1j * (u @ sin)).mean(axis=1)
    return np.log10(np.abs(c) + 1e-30)
