"""A shipped model in use: the TorchScript artifact, its manifest, and the transforms
between the featurizer's windows (nm, nm/s) and what the network reads and writes.

The manifest says how the network was trained (``target``): ``raw`` forecasts u and
u-dot; ``residual`` forecasts what is left after the window's fitted fundamental (added
back here); ``delta`` forecasts the change from this period to the next. Nothing here
needs the Python model class: the artifact is loaded by :mod:`afm_core.model.export`.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from afm_core.config import UserError, input_file
from afm_core.model import export
from afm_core.model.qrnn import CHUNKED_BELOW
from afm_core.model.shipped import DEFAULT_MODEL
from afm_core.model.transforms import Normalisation, target_io

#: (window x time step) rows a model call aims at when a batch may be cut along time, and
#: the fewest steps a slice has (each call costs its own launches): 30 steps of 32 windows
#: keep each layer's taps and gates in cache (measured: the shipped 3 x 64 model on 32 x
#: 300, one thread, 54 ms in one call, 43 ms in ten slices of 30 steps, no faster in 20)
CALL_ROWS = 1024
MIN_SPAN = 30


class ModelMismatch(ValueError):  # noqa: N818 (a mismatch, not a bug)
    """The windows a stream carries are not the windows the model was trained on."""


@dataclass
class Step:
    """One call over B windows: the forecast of the next ``horizon`` points of both
    channels (nm, nm/s), the cell states c_t of every unit and the state to carry.

    ``cells`` holds every layer's units side by side, unit index = layer * m + unit
    (the flags read all layers: the first ones stay closer to the input's harmonics)."""

    forecast: np.ndarray  # float32 (B, horizon, 2)
    cells: np.ndarray  # float32 (B, N, L m)
    state: list[torch.Tensor]


def _norm(d: dict) -> Normalisation:
    return Normalisation(tuple(d["offset"]), tuple(d["scale"]))


class Predictor:
    def __init__(self, module: torch.jit.ScriptModule, manifest: dict[str, Any]):
        self.module = module
        self.manifest = manifest
        self.points = int(manifest["points_per_period"])
        self.horizon = int(module.horizon)
        self.channels = list(manifest["channels"])
        self.target = manifest.get("target", "raw")
        self.norm = _norm(manifest["normalisation"])
        self.out_norm = _norm(manifest.get("output_normalisation", manifest["normalisation"]))

    @classmethod
    def load(cls, path: str | os.PathLike[str] | None = None) -> Predictor:
        """The model at ``path`` (default: the shipped one). UserError (a ValueError) if
        it is none: missing, not a TorchScript archive, or without its manifest."""
        path = input_file(path or DEFAULT_MODEL, "a model (model.ts with its model.json)", ".ts")
        try:
            module, manifest = export.load(path)
        except RuntimeError as exc:  # torch's text is a paragraph: its first sentence
            why = str(exc).split(". ")[0].strip()
            raise UserError(
                f"{path}: not a TorchScript model ({why}); give a model.ts of afm train"
            ) from None
        except FileNotFoundError:
            raise UserError(
                f"{path} has no manifest beside it ({export.manifest_path(path)}); a model "
                "is the model.ts and model.json that afm train writes"
            ) from None
        except json.JSONDecodeError as exc:
            raise UserError(f"{export.manifest_path(path)}: not a model manifest ({exc})") from None
        module.eval()
        try:
            return cls(module, manifest)
        except KeyError as exc:
            meta = export.manifest_path(path)
            raise UserError(f"{meta}: not a model manifest (no {exc})") from None

    def check_stream(self, points_per_period: int, channels: list[str]) -> None:
        """Raise ModelMismatch unless a stream's windows are what the model reads."""
        if points_per_period != self.points or list(channels) != self.channels:
            raise ModelMismatch(
                f"the model reads {self.points} points a period of {self.channels}; the "
                f"stream carries {points_per_period} of {list(channels)} (set the "
                f"featurizer's points per period to {self.points}, or load another model)"
            )

    def _io(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(network input, what to add back to its denormalised output)."""
        return target_io(x, self.target, self.horizon)

    def _span(self, batch: int, steps: int) -> int:
        """Time steps a model call takes: slices of about ``CALL_ROWS`` rows where that is
        exact, else the whole window. Exact when the network pools with its plain loop at
        this batch (pool_block 0, or -1 and batch x hidden >= CHUNKED_BELOW, the rule the
        artifact's ``auto_block`` applies): carrying the state from slice to slice then
        repeats the one pass step for step, and every GEMM row is the same dot products
        (checked bit for bit in tests/unit/test_predictor_slices.py). The chunked scan's
        blocks depend on the length, so its results would change in the last bits."""
        cfg = self.manifest.get("model", {})
        pool, hidden = cfg.get("pool_block"), cfg.get("hidden", 0)
        if not (pool == 0 or (pool == -1 and batch * hidden >= CHUNKED_BELOW)):
            return steps
        slices = max(1, min(-(-batch * steps // CALL_ROWS), steps // MIN_SPAN))
        return max(1, -(-steps // slices))

    def _forward(
        self, xin: np.ndarray, state: list[torch.Tensor] | None, cells: bool
    ) -> tuple[torch.Tensor, np.ndarray | None, list[torch.Tensor]]:
        """The network over normalised windows xin float32 (B, T, n), in slices along time
        (:meth:`_span`): (its forecast, every layer's cells side by side float32
        (B, T, L m) if asked for, the state after the last step)."""
        batch, steps = xin.shape[:2]
        span = self._span(batch, steps)
        t = torch.from_numpy(xin)
        out: np.ndarray | None = None
        with torch.inference_mode():
            for lo in range(0, max(steps, 1), span):
                y, c, state = self.module(t[:, lo : lo + span], state)
                if not cells:
                    continue
                if out is None:
                    out = np.empty((batch, steps, sum(ci.shape[2] for ci in c)), np.float32)
                col = 0
                for ci in c:
                    out[:, lo : lo + span, col : col + ci.shape[2]] = ci.numpy()
                    col += ci.shape[2]
        return y, out, state

    def __call__(self, x: np.ndarray, state: list[torch.Tensor] | None = None) -> Step:
        """Forecast after windows x float32 (B, N, 2) in nm and nm/s."""
        y, cells, new_state = self._run(x, state, cells=True)
        assert cells is not None
        return Step(y, cells, new_state)

    def _run(
        self, x: np.ndarray, state: list[torch.Tensor] | None, cells: bool
    ) -> tuple[np.ndarray, np.ndarray | None, list[torch.Tensor]]:
        """(forecast float32 (B, horizon, 2) in nm and nm/s, the cells if asked for, the
        state to carry) after windows x float32 (B, N, 2)."""
        x = np.asarray(x, np.float32)
        xin, back = self._io(x)
        y, c, new_state = self._forward(self.norm.apply(xin), state, cells)
        y = y.numpy() * np.asarray(self.out_norm.scale, np.float32)
        y += np.asarray(self.out_norm.offset, np.float32) + back
        return y.astype(np.float32), c, new_state

    def next_period(self, x: np.ndarray, periods: int = 1) -> np.ndarray:
        """The paper's rolling forecast (Appendix A.2): predict ``horizon`` points, slide
        the window by as many (its last N - horizon points plus the prediction), repeat.
        float32 (B, periods N, 2)."""
        window = np.asarray(x, np.float32)
        out = []
        need = periods * self.points
        while sum(o.shape[1] for o in out) < need:
            y = self._run(window, None, cells=False)[0]  # the cells are not needed
            out.append(y)
            window = np.concatenate([window[:, self.horizon :], y], axis=1)
        return np.concatenate(out, axis=1)[:, :need]
