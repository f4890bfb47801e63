"""The shipped artifact: a TorchScript archive plus a JSON manifest beside it.

This is the only module that calls ``torch.jit`` (DESIGN.md: TorchScript is deprecated
upstream, so its calls stay in one place). torch 2.13 warns on every
``torch.jit.script/save/load``; those DeprecationWarnings, and only those, are silenced
here, by message and category. A ``torch.export`` artifact (ExportedProgram, saved with
``torch.export.save``) would be added in this module, beside these functions, when the
inference service moves off TorchScript.

The archive needs no Python model class to load: ``torch.jit.load(path)`` alone gives a
module with ``forward(x, state)``, the signature of :class:`afm_core.model.qrnn.QRNN`,
and ints ``input_size``, ``points``, ``horizon``. The whole next period is forecast by
the predictor (``afm_core.model.predictor``), which knows the manifest's target (the
shipped model predicts the change from the last period, not the deflection itself).
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from afm_core.model.qrnn import QRNN

# The exact text torch 2.13 warns with (not the "not supported in Python 3.14+" variant,
# which is a real risk and should be seen).
_JIT_DEPRECATED = r"`torch\.jit\.(script|save|load)` is deprecated\. Please switch to"


@contextmanager
def _jit_deprecation_silenced() -> Iterator[None]:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_JIT_DEPRECATED, category=DeprecationWarning)
        yield


class _Artifact(nn.Module):
    """The scripted interface of a QRNN: its forward and its sizes."""

    def __init__(self, model: QRNN):
        super().__init__()
        self.model = model
        self.input_size = model.input_size
        self.points = model.points
        self.horizon = model.horizon

    def forward(
        self, x: Tensor, state: list[Tensor] | None = None
    ) -> tuple[Tensor, list[Tensor], list[Tensor]]:
        return self.model(x, state)


def script(model: QRNN) -> torch.jit.ScriptModule:
    """TorchScript of ``model``; the model itself is not modified."""
    with _jit_deprecation_silenced():
        return torch.jit.script(_Artifact(model))


def manifest_path(path: str | os.PathLike[str]) -> Path:
    """Where the manifest of the archive at ``path`` lives: the same name, ``.json``."""
    return Path(path).with_suffix(".json")


def save(
    model: QRNN | torch.jit.ScriptModule, path: str | os.PathLike[str], manifest: dict[str, Any]
) -> Path:
    """Write the TorchScript archive to ``path`` and ``manifest`` as JSON beside it.

    ``model`` is a QRNN (scripted here) or the result of :func:`script`. Both files are
    written to a temporary name and renamed, so a reader never sees half an artifact.
    Returns the manifest's path.
    """
    path = Path(path)
    meta = manifest_path(path)
    if meta == path:
        raise ValueError(f"the archive cannot itself be named .json: {path}")
    text = json.dumps(manifest, indent=2, sort_keys=True)  # fail before writing anything
    scripted = model if isinstance(model, torch.jit.ScriptModule) else script(model)
    tmp = path.with_name(path.name + ".tmp")
    with _jit_deprecation_silenced():
        torch.jit.save(scripted, str(tmp))
    os.replace(tmp, path)
    tmp_meta = meta.with_name(meta.name + ".tmp")
    tmp_meta.write_text(text + "\n")
    os.replace(tmp_meta, meta)
    return meta


def load(path: str | os.PathLike[str]) -> tuple[torch.jit.ScriptModule, dict[str, Any]]:
    """The archive at ``path`` (on CPU) and the manifest beside it."""
    with _jit_deprecation_silenced():
        module = torch.jit.load(str(path), map_location="cpu")
    return module, json.loads(manifest_path(path).read_text())
