"""``afm bench model``: QRNN forward speed beside a same-size LSTM and the machine's own
matmul rate, measured in the same run (CPU, torch.set_num_threads as given)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch
from torch import nn

from afm_core.model import export
from afm_core.model.qrnn import QRNN, QRNNConfig

SIZES = {
    "default": QRNNConfig(hidden=64, layers=3, points=300),
    "paper": QRNNConfig(hidden=352, layers=3, points=1500),
}


def qrnn_flops(cfg: QRNNConfig) -> float:
    """Floating-point operations of one forward window (multiply-adds count 2)."""
    total = 0.0
    n_in = cfg.input_size
    for _ in range(cfg.layers):
        total += cfg.points * (2 * cfg.kernel * n_in * 3 * cfg.hidden + 8 * cfg.hidden)
        n_in = cfg.hidden
    total += 2 * cfg.hidden * (cfg.horizon or cfg.points // 3) * cfg.input_size
    return total


class _LSTMForecaster(nn.Module):
    def __init__(self, cfg: QRNNConfig) -> None:
        super().__init__()
        self.lstm = nn.LSTM(cfg.input_size, cfg.hidden, cfg.layers, batch_first=True)
        self.head = nn.Linear(cfg.hidden, (cfg.horizon or 0) * cfg.input_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, _ = self.lstm(x)
        return self.head(h[:, -1])


def _time(fn: Callable[[], object], reps: int) -> float:
    fn()  # warm up
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def matmul_gflops(n: int = 1024, reps: int = 10) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2 * n**3 / _time(lambda: a @ b, reps) / 1e9


def bench_model(sizes=("default", "paper"), batches=(1, 32), threads: int = 2) -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    peak = matmul_gflops()
    out: dict = {
        "benchmark": "model",
        "threads": threads,
        "matmul_gflops": round(peak, 1),
        "results": [],
    }
    for name in sizes:
        base = SIZES[name]
        flops = qrnn_flops(base)
        for batch in batches:
            x = torch.randn(batch, base.points, base.input_size)
            reps = 5 if flops * batch < 5e10 else 2
            impls = {
                "qrnn (shipped: fo-pool chosen by shape)": export.script(QRNN(base)),
                "qrnn (scripted sequential fo-pool)": export.script(
                    QRNN(QRNNConfig(**{**base.to_dict(), "pool_block": 0}))
                ),
                "lstm (same hidden size and layers)": _LSTMForecaster(base).eval(),
            }
            for impl, model in impls.items():
                with torch.inference_mode():
                    s = _time(lambda model=model, x=x: model(x), reps)
                row = {
                    "size": name,
                    "batch": batch,
                    "impl": impl,
                    "ms_per_window": round(1e3 * s / batch, 3),
                    "windows_per_s": round(batch / s, 1),
                }
                if impl.startswith("qrnn"):
                    row["gflops"] = round(flops * batch / s / 1e9, 1)
                    row["fraction_of_matmul"] = round(flops * batch / s / 1e9 / peak, 3)
                out["results"].append(row)
    out["targets"] = {
        "paper": ">= 0.8 of the matmul rate",
        "default": ">= 2000 windows/s at batch 32",
    }
    out["flops_per_window"] = {n: qrnn_flops(SIZES[n]) for n in sizes}
    return out
