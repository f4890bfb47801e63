"""``afm train``: the QRNN forecaster trained on simulated sweeps (paper Appendix A.2/A.3).

Data: dataset1 sweeps at several drive amplitudes, forward and backward, with the
transient periods after every frequency step (steady orbits repeat exactly, so they
alone teach nothing) and photodetector noise as the featurizer's windows carry it.
Every fifth frequency is held out for validation. Or (``population`` N > 0) N geometries
drawn from :data:`afm_core.model.population.CALIBRATION` (never the held-out family),
each swept over its own grid with its own noise level, every fifth frequency of each
grid held out. Adam, lr 1e-3, batch 25 (Table A.1); loss: mean squared error of the next
horizon points of both channels, normalised (u-dot weighted by ``udot_weight``), against
the noise-free next period (inputs carry the noise).

Writes to OUT: checkpoint.pt (weights, the config that rebuilds the model, the
normalisation), model.ts + model.json (the TorchScript artifact and its manifest) and
loss.png (the paper's Fig. 11). Forecast skill is reported against persistence (the
next period predicted as a copy of this one). The manifest also carries the mode flags:
probes calibrated on training geometries (afm_core.model.evaluate.calibrate_model), each
mode alerting by default from the source with the higher held-out F1.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from afm_core.model import export
from afm_core.model import population as pop
from afm_core.model.data import Windows, from_sweep
from afm_core.model.qrnn import QRNN, QRNNConfig
from afm_core.model.transforms import Normalisation, target_io
from afm_core.sim.params import preset
from afm_core.sim.sweep import run_sweep, sweep_omegas


@dataclass(frozen=True)
class TrainPreset:
    """A model size and the data it is trained on."""

    name: str
    model: QRNNConfig
    y_values: tuple[float, ...] = (0.0063, 0.0041, 0.0031)
    omega_step: float = 0.002
    transient_periods: int = 20
    noise_rms_nm: float = 0.035  # 0.5 % of a one-gap sine's RMS (7.07 nm)
    epochs: int = 20
    batch: int = 25
    lr: float = 1e-3
    seed: int = 0
    holdout_every: int = 5
    #: "raw": forecast u and u-dot; "residual": forecast what is left after the fitted
    #: fundamental of the input window (MEASUREMENTS section 8: the lever that worked);
    #: "delta": forecast the change from this period to the next
    target: str = "residual"
    #: forecast the noise-free next period from noisy inputs (False: the noisy one)
    clean_targets: bool = True
    #: fit the mode-flag probes (afm_core.model.flags) after training and store them
    calibrate: bool = True
    #: 0: dataset1 at y_values; N > 0: N geometries of population.CALIBRATION (y_values
    #: and omega_step then unused: each member has its own drive and grid)
    population: int = 0
    #: the seed of the drawn geometries: afm eval draws its calibration members with
    #: seed 0 and its in-family test members with 1000, so training ones are apart
    population_seed: int = 2000
    #: population: each member at the noise level it draws (False: noise_rms_nm for all)
    member_noise: bool = True
    #: weight of the u-dot channel in the training loss (1: plain MSE); the derivative
    #: carries the higher harmonics k times louder than u does
    udot_weight: float = 1.0


#: transient periods a step when training on the population: the live emulator plays
#: 100-900 periods after each step, the first ones matter most
POPULATION_TRANSIENT_PERIODS = 50


PRESETS = {
    # a CPU size: 3 x 64 units over 300 points a period (afm bench model: about 1600
    # windows/s at batch 32 on 2 cores, 0.4 GFLOP a window)
    "default": TrainPreset("default", QRNNConfig(hidden=64, layers=3, points=300), epochs=12),
    # the paper's size: 3 x 352 units over 1500 points (about 13 GFLOP a window: a GPU size)
    "paper": TrainPreset("paper", QRNNConfig(hidden=352, layers=3, points=1500), epochs=100),
}


@dataclass
class History:
    train: list[float] = field(default_factory=list)
    val: list[float] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)


def build_data(
    p: TrainPreset,
    progress: Callable[[str, int], Callable[[int], None] | None],
    cache: Path | None = None,
    log: Callable[[str], None] = lambda line: None,
) -> tuple[Windows, Windows]:
    """(train, validation) windows: from dataset1 sweeps at p.y_values, or from
    p.population geometries of the calibration ranges (:func:`population_data`)."""
    if p.population > 0:
        return population_data(p, training_members(p), progress, cache, log)
    rng = np.random.default_rng(p.seed)
    base = preset("dataset1")
    omegas = sweep_omegas(0.97, 1.07, p.omega_step)
    parts = []
    for y in p.y_values:
        cb = progress(f"sweep y={y:g}", 2 * omegas.size)
        r = run_sweep(
            base.model_copy(update={"y": y}),
            omegas,
            "both",
            p.model.points,
            progress=cb,
            transient_periods=p.transient_periods,
        )
        parts.append(
            from_sweep(
                r,
                p.model.horizon,
                steady_samples=2,
                noise_rms_nm=p.noise_rms_nm,
                rng=rng,
                noisy_targets=not p.clean_targets,
            )
        )
    w = Windows.concat(parts)
    f_index = np.round((w.omega - 0.97) / p.omega_step).astype(int)
    held = f_index % p.holdout_every == 0
    return w.subset(~held), w.subset(held)


def training_members(p: TrainPreset) -> list[pop.Member]:
    """The p.population geometries a population preset trains on (seeded)."""
    return pop.sample(pop.CALIBRATION, p.population, p.population_seed, prefix="train")


def population_data(
    p: TrainPreset,
    members: list[pop.Member],
    progress: Callable[[str, int], Callable[[int], None] | None],
    cache: Path | None = None,
    log: Callable[[str], None] = lambda line: None,
) -> tuple[Windows, Windows]:
    """(train, validation) windows of ``members``, each swept forward and backward over
    its own grid with p.transient_periods after every step (cached by content in
    ``cache``), noise at its own level (or p.noise_rms_nm); every p.holdout_every-th
    frequency of each member's grid held out. Windows.sweep indexes ``members``."""
    from afm_core.model.evaluate.conditions import ONE_GAP_RMS_NM, simulate_member

    rng = np.random.default_rng(p.seed)
    train_parts, val_parts = [], []
    for i, m in enumerate(members):
        t = time.perf_counter()
        r = simulate_member(m, p.model.points, p.transient_periods, cache, progress)
        noise = m.noise_percent / 100 * ONE_GAP_RMS_NM if p.member_noise else p.noise_rms_nm
        w = from_sweep(
            r,
            p.model.horizon,
            steady_samples=2,
            noise_rms_nm=noise,
            rng=rng,
            noisy_targets=not p.clean_targets,
            sweep_index=i,
        )
        # by the index in the member's grid: the fine stretch makes the steps uneven
        held = np.searchsorted(m.omegas, w.omega) % p.holdout_every == 0
        train_parts.append(w.subset(~held))
        val_parts.append(w.subset(held))
        log(
            f"geometry {i + 1}/{len(members)} {m.name}: K2 {m.params.K[1]:g}, "
            f"K3 {m.params.K[2]:g}, y {m.params.y:g}, noise {noise:.3f} nm, {len(w)} windows "
            f"({time.perf_counter() - t:.0f} s)"
        )
    return Windows.concat(train_parts), Windows.concat(val_parts)


def model_io(w: Windows, target: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(input, output, what to add back to a forecast) for the training target."""
    xin, back = target_io(w.x, target, w.y.shape[1])
    return xin, w.y - back, back


def _tensors(x: np.ndarray, y: np.ndarray, norm: Normalisation, out_norm: Normalisation):
    return torch.from_numpy(norm.apply(x)), torch.from_numpy(out_norm.apply(y))


def persistence_nrmse(w: Windows) -> float:
    """NRMSE of predicting the next horizon as the same phases of this period, over the
    peak-to-peak of u (the baseline any forecaster must beat)."""
    h = w.y.shape[1]
    err = w.y[..., 0] - w.x[:, :h, 0]
    ptp = np.ptp(w.x[..., 0], axis=1).mean()
    return float(np.sqrt(np.mean(err**2)) / ptp)


def model_nrmse(
    model: QRNN, w: Windows, norm: Normalisation, out_norm: Normalisation, target: str = "raw"
) -> float:
    xin, yout, back = model_io(w, target)
    x, _ = _tensors(xin, yout, norm, out_norm)
    with torch.no_grad():
        pred = torch.cat([model(x[i : i + 256])[0] for i in range(0, len(x), 256)]).numpy()
    pred_u = pred[..., 0] * out_norm.scale[0] + out_norm.offset[0] + back[..., 0]
    err = w.y[..., 0] - pred_u
    ptp = np.ptp(w.x[..., 0], axis=1).mean()
    return float(np.sqrt(np.mean(err**2)) / ptp)


def train(
    p: TrainPreset,
    out: str | Path,
    progress: Callable[[str, int], Callable[[int], None] | None] = lambda label, n: None,
    log: Callable[[str], None] = print,
    cache: Path | None = None,
) -> dict:
    """Train preset ``p`` and write its checkpoint, artifact, manifest and loss plot
    (population sweeps cached by content in ``cache``, if given)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(p.seed)
    # Gradients shrink by f at every step back through the recurrence into float32
    # denormals, which the CPU handles ~7x slower (measured: 606 -> 87 ms a step).
    torch.set_flush_denormal(True)
    t0 = time.perf_counter()
    tr, va = build_data(p, progress, cache, log)
    xin, yout, _ = model_io(tr, p.target)
    norm = Normalisation.fit(xin)
    out_norm = Normalisation.fit(yout)  # targets on their own scale (a delta is small)
    xt, yt = _tensors(xin, yout, norm, out_norm)
    xv, yv = _tensors(*model_io(va, p.target)[:2], norm, out_norm)
    log(
        f"data: {len(tr)} training and {len(va)} validation windows "
        f"({time.perf_counter() - t0:.1f} s)"
    )
    model = QRNN(p.model)
    opt = torch.optim.Adam(model.parameters(), lr=p.lr)
    gen = torch.Generator().manual_seed(p.seed)
    weight = torch.tensor([1.0, p.udot_weight]) / ((1.0 + p.udot_weight) / 2)
    hist = History()
    for epoch in range(p.epochs):
        model.train()
        order = torch.randperm(len(xt), generator=gen)
        cb = progress(f"epoch {epoch + 1}/{p.epochs}", len(order))
        total = 0.0
        for i in range(0, len(order), p.batch):
            idx = order[i : i + p.batch]
            loss = torch.mean((model(xt[idx])[0] - yt[idx]) ** 2 * weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
            if cb:
                cb(len(idx))
        model.eval()
        with torch.no_grad():  # plain MSE, comparable whatever the loss's weights
            val = float(
                sum(
                    torch.sum((model(xv[i : i + 512])[0] - yv[i : i + 512]) ** 2)
                    for i in range(0, len(xv), 512)
                )
                / yv.numel()
            )
        hist.train.append(total / len(xt))
        hist.val.append(val)
        hist.seconds.append(time.perf_counter() - t0)
        log(f"epoch {epoch + 1}: train {hist.train[-1]:.4g}  validation {val:.4g}")

    transient = va.subset(va.period >= 0)
    metrics = {
        "validation_mse_normalised": hist.val[-1],
        "transient_nrmse": model_nrmse(model, transient, norm, out_norm, p.target),
        "transient_persistence_nrmse": persistence_nrmse(transient),
    }
    metrics["transient_skill_vs_persistence"] = 1 - (
        metrics["transient_nrmse"] / metrics["transient_persistence_nrmse"]
    )
    manifest = {
        "preset": p.name,
        "model": p.model.to_dict(),
        "points_per_period": p.model.points,
        "channels": ["u_nm", "udot_nm_per_s"],
        "normalisation": norm.to_dict(),
        "output_normalisation": out_norm.to_dict(),
        "target": p.target,
        "input_transform": "subtract the window's fitted fundamental (mean + drive sine and "
        "cosine) and add it back to the forecast"
        if p.target == "residual"
        else "none",
        "training": {
            "data": _describe_data(p),
            "udot_weight": p.udot_weight,
            "epochs": p.epochs,
            "batch": p.batch,
            "lr": p.lr,
            "seed": p.seed,
            "train_windows": len(tr),
            "validation_windows": len(va),
            "seconds": hist.seconds[-1] if hist.seconds else 0.0,
        },
        "metrics": metrics,
        "history": {"train": hist.train, "validation": hist.val},
    }
    if p.calibrate:
        from afm_core.model.evaluate import cache_dir, calibrate_model
        from afm_core.model.predictor import Predictor

        model.eval()
        manifest["flags"] = calibrate_model(
            Predictor(model, manifest), cache_dir(), progress=progress, log=log, seed=p.seed
        )
    torch.save(
        {
            "config": p.model.to_dict(),
            "state_dict": model.state_dict(),
            "normalisation": norm.to_dict(),
            "output_normalisation": out_norm.to_dict(),
        },
        out / "checkpoint.pt",
    )
    export.save(model, out / "model.ts", manifest)
    plot_losses(hist, out / "loss.png", p.name)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return manifest


def _describe_data(p: TrainPreset) -> str:
    targets = ", noise-free targets" if p.clean_targets else " and targets"
    if p.population > 0:
        members = training_members(p)
        noise = "each geometry's own noise" if p.member_noise else f"noise {p.noise_rms_nm} nm RMS"
        return (
            f"{p.population} geometries of {pop.CALIBRATION.describe()} (seed "
            f"{p.population_seed}: {', '.join(m.name for m in members)}), each over its own "
            f"grid, forward and backward, {p.transient_periods} transient periods a step, "
            f"{noise} on the inputs{targets}; every {p.holdout_every}th frequency of "
            "each grid held out"
        )
    return (
        f"dataset1, y in {list(p.y_values)}, Omega 0.97..1.07 step {p.omega_step}, forward "
        f"and backward, {p.transient_periods} transient periods a step, noise "
        f"{p.noise_rms_nm} nm RMS on the inputs{targets}; every {p.holdout_every}th "
        "frequency held out"
    )


def plot_losses(hist: History, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    epochs = np.arange(1, len(hist.train) + 1)
    ax.semilogy(epochs, hist.train, label="training")
    ax.semilogy(epochs, hist.val, label="validation (held-out frequencies)")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE (normalised)")
    ax.set_title(f"QRNN {title}")
    ax.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)
