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
from afm_core.model.shipped import DEFAULT_MODEL
from afm_core.model.transforms import Normalisation, target_io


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

    def __call__(self, x: np.ndarray, state: list[torch.Tensor] | None = None) -> Step:
        """Forecast after windows x float32 (B, N, 2) in nm and nm/s."""
        x = np.asarray(x, np.float32)
        xin, back = self._io(x)
        with torch.inference_mode():
            y, cells, new_state = self.module(torch.from_numpy(self.norm.apply(xin)), state)
        y = y.numpy() * np.asarray(self.out_norm.scale, np.float32)
        y += np.asarray(self.out_norm.offset, np.float32) + back
        return Step(y.astype(np.float32), torch.cat(cells, dim=2).numpy(), new_state)

    def next_period(self, x: np.ndarray, periods: int = 1) -> np.ndarray:
        """The paper's rolling forecast (Appendix A.2): predict ``horizon`` points, slide
        the window by as many (its last N - horizon points plus the prediction), repeat.
        float32 (B, periods N, 2)."""
        window = np.asarray(x, np.float32)
        out = []
        need = periods * self.points
        while sum(o.shape[1] for o in out) < need:
            y = self(window).forecast
            out.append(y)
            window = np.concatenate([window[:, self.horizon :], y], axis=1)
        return np.concatenate(out, axis=1)[:, :need]
