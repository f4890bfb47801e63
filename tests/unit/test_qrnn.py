"""The QRNN: fo-pool against its reference, causality, streaming, shapes, export, training."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import warnings

import pytest
import torch

from afm_core.model import export
from afm_core.model.qrnn import (
    QRNN,
    QRNNConfig,
    QRNNLayer,
    auto_block,
    fo_pool,
    fo_pool_reference,
)

SMALL = QRNNConfig(input_size=2, hidden=12, layers=3, kernel=6, points=30)


def _model(config: QRNNConfig = SMALL, seed: int = 0) -> QRNN:
    torch.manual_seed(seed)
    return QRNN(config).eval()


def _gates(kind: str, shape: tuple[int, ...], gen: torch.Generator) -> torch.Tensor:
    """Forget gates spread over (0, 1), or crowded near 0 or near 1 (long memory)."""
    noise = torch.randn(shape, generator=gen)
    if kind == "uniform":
        return torch.rand(shape, generator=gen)
    centre = {"near0": 1e-3, "near1": 0.998}[kind]
    return torch.sigmoid(math.log(centre / (1 - centre)) + 0.2 * noise)


# --- fo-pool ---------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["uniform", "near0", "near1"])
@pytest.mark.parametrize("with_c0", [False, True])
@pytest.mark.parametrize("block", [-1, 0, 7, 20])
def test_fast_fo_pool_matches_reference(kind: str, with_c0: bool, block: int) -> None:
    gen = torch.Generator().manual_seed(1)
    T, B, m = 401, 2, 8  # 401 is no multiple of 7 or 20: the padded last block is used
    f = _gates(kind, (T, B, m), gen)
    z = torch.tanh(2 * torch.randn(T, B, m, generator=gen))
    c0 = 3 * torch.randn(B, m, generator=gen) if with_c0 else None
    ref = fo_pool_reference(f, z, c0)
    fast = fo_pool(f, z, c0, block)
    assert fast.shape == (T, B, m)
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=0)
    # and both are right, not merely alike: the float64 recurrence
    exact = fo_pool_reference(f.double(), z.double(), None if c0 is None else c0.double())
    torch.testing.assert_close(fast.double(), exact, atol=1e-5, rtol=0)


def test_fo_pool_edge_cases() -> None:
    f = torch.rand(5, 1, 3)
    z = torch.randn(5, 1, 3)
    c0 = torch.randn(1, 3)
    # f = 1 holds the cell, f = 0 takes the candidate
    torch.testing.assert_close(fo_pool(torch.ones_like(f), z, c0, 2), c0.expand(5, 1, 3))
    torch.testing.assert_close(fo_pool(torch.zeros_like(f), z, c0, 2), z)
    assert fo_pool(f[:0], z[:0], c0).shape == (0, 1, 3)
    assert auto_block(1500, 352) == 39 and auto_block(1500, 32 * 352) == 0


def test_chunked_fo_pool_gradients() -> None:
    gen = torch.Generator().manual_seed(2)
    f = torch.rand(23, 2, 3, generator=gen, dtype=torch.float64).requires_grad_()
    z = torch.randn(23, 2, 3, generator=gen, dtype=torch.float64).requires_grad_()
    c0 = torch.randn(2, 3, generator=gen, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda f, z, c0: fo_pool(f, z, c0, 5), (f, z, c0))


# --- the layer and the stack -----------------------------------------------------------


def test_layer_is_causal() -> None:
    torch.manual_seed(3)
    layer = QRNNLayer(2, 8, kernel=6)
    x = torch.randn(40, 3, 2)
    t = 17
    x2 = x.clone()
    x2[t] += 1.0
    with torch.no_grad():
        h, c, _, _ = layer(x)
        h2, c2, _, _ = layer(x2)
    torch.testing.assert_close(h2[:t], h[:t], atol=1e-7, rtol=0)
    torch.testing.assert_close(c2[:t], c[:t], atol=1e-7, rtol=0)
    assert (h2[t] - h[t]).abs().max() > 1e-3  # the change does arrive at t


def test_model_is_causal() -> None:
    model = _model()
    x = torch.randn(2, 30, 2)
    t = 11
    x2 = x.clone()
    x2[:, t:] = torch.randn(2, 30 - t, 2)
    with torch.no_grad():
        _, cells, _ = model(x)
        _, cells2, _ = model(x2)
    for c, c2 in zip(cells, cells2, strict=True):
        torch.testing.assert_close(c2[:, :t], c[:, :t], atol=1e-7, rtol=0)
        assert (c2[:, t:] - c[:, t:]).abs().max() > 1e-4


def test_streaming_in_chunks_equals_one_pass() -> None:
    model = _model()
    x = torch.randn(2, 60, 2)
    with torch.no_grad():
        y, cells, state = model(x)
        # the middle chunk is shorter than the k - 1 = 5 inputs the convolution carries
        state_s = None
        parts: list[list[torch.Tensor]] = []
        for lo, hi in ((0, 25), (25, 28), (28, 60)):
            y_s, cells_s, state_s = model(x[:, lo:hi], state_s)
            parts.append(cells_s)
    for i, c in enumerate(cells):
        torch.testing.assert_close(torch.cat([p[i] for p in parts], 1), c, atol=1e-5, rtol=0)
    torch.testing.assert_close(y_s, y, atol=1e-5, rtol=0)
    for s, s_one in zip(state_s, state, strict=True):
        torch.testing.assert_close(s, s_one, atol=1e-5, rtol=0)


def test_shapes_of_forecast_cells_and_state() -> None:
    model = _model()
    assert model.horizon == SMALL.points // 3 == 10
    B, T = 4, 30
    y, cells, state = model(torch.randn(B, T, 2))
    assert y.shape == (B, 10, 2)
    assert [c.shape for c in cells] == [(B, T, 12)] * 3
    # per layer: last cell (B, m), last k - 1 = 5 inputs (B, 5, n_i)
    assert [s.shape for s in state] == [(B, 12), (B, 5, 2)] + [(B, 12), (B, 5, 12)] * 2
    # the carried state owns its memory: no view pinning the window's buffers
    assert all(s.untyped_storage().nbytes() == s.numel() * s.element_size() for s in state)


def test_config_round_trip() -> None:
    cfg = QRNNConfig(hidden=352, points=1500)
    assert cfg.horizon == 500
    d = cfg.to_dict()
    assert d["horizon"] == 500 and QRNNConfig.from_dict(d) == cfg
    assert QRNN(QRNNConfig.from_dict(SMALL.to_dict())).horizon == 10
    with pytest.raises(ValueError, match="unknown"):
        QRNNConfig.from_dict({**d, "hiden": 3})
    with pytest.raises(ValueError, match="hidden"):
        QRNNConfig(hidden=0)


# --- the TorchScript artifact ----------------------------------------------------------

# Runs in a fresh interpreter with nothing of this project importable.
_LOADER = """
import sys, torch
m = torch.jit.load(sys.argv[1])
x = torch.load(sys.argv[2])
with torch.no_grad():
    y, cells, state = m(x, None)
assert not any(k.startswith("afm_core") for k in sys.modules), "project imported"
torch.save({"y": y, "cells": cells, "state": state,
            "points": m.points, "horizon": m.horizon}, sys.argv[3])
"""


def test_torchscript_artifact_loads_without_the_project(tmp_path) -> None:
    model = _model()
    manifest = {
        "config": model.config.to_dict(),
        "normalisation": {"mean": [0.0, 0.1], "std": [1.0, 2.5]},
        "selected_units": [3, 7],
        "note": "modal interaction, ü",
    }
    path = tmp_path / "qrnn.pt"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        meta = export.save(model, path, manifest)
        loaded, manifest_back = export.load(path)
    assert not [w for w in caught if "torch.jit" in str(w.message)], caught
    assert meta == tmp_path / "qrnn.json" and manifest_back == manifest
    assert QRNNConfig.from_dict(manifest_back["config"]) == model.config

    x = torch.randn(2, 30, 2)
    torch.save(x, tmp_path / "x.pt")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    # -I: isolated, neither PYTHONPATH nor the working directory on sys.path
    cmd = [sys.executable, "-I", "-W", "ignore::DeprecationWarning", "-c", _LOADER]
    run = subprocess.run(
        [*cmd, "qrnn.pt", "x.pt", "out.pt"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    out = torch.load(tmp_path / "out.pt")
    with torch.no_grad():
        y, cells, state = model(x)
    assert (out["points"], out["horizon"]) == (30, 10)
    torch.testing.assert_close(out["y"], y, atol=1e-6, rtol=0)
    for a, b in zip(out["cells"] + out["state"], cells + state, strict=True):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
    # the in-process load agrees too
    torch.testing.assert_close(loaded(x)[0], y, atol=1e-6, rtol=0)


def test_save_refuses_what_json_cannot_hold(tmp_path) -> None:
    with pytest.raises(TypeError):
        export.save(_model(), tmp_path / "m.pt", {"bad": object()})
    assert not list(tmp_path.iterdir())  # nothing half-written


# --- it learns -------------------------------------------------------------------------


def test_learns_a_sine_forecast() -> None:
    """50 Adam steps on one-period windows of (u, u̇) of a sine of random phase and size."""
    torch.manual_seed(0)
    N, horizon = 24, 8
    model = QRNN(QRNNConfig(hidden=16, layers=2, points=N))
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    phase = 2 * math.pi * torch.arange(N + horizon) / N

    def batch(n: int) -> tuple[torch.Tensor, torch.Tensor]:
        phi = 2 * math.pi * torch.rand(n, 1)
        amp = 0.5 + torch.rand(n, 1)
        seq = torch.stack([amp * torch.sin(phase + phi), amp * torch.cos(phase + phi)], -1)
        return seq[:, :N], seq[:, N:]

    x_val, y_val = batch(256)

    def val_loss() -> float:
        with torch.no_grad():
            return torch.mean((model(x_val)[0] - y_val) ** 2).item()

    before = val_loss()
    for _ in range(50):
        x, y = batch(32)
        loss = torch.mean((model(x)[0] - y) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = val_loss()
    assert after < before / 5, (before, after)
