"""The paper's Fig. 2 from a sweep: response against drive frequency, modes as colour."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from afm_core.sim.sweep import BACKWARD, FORWARD, SweepResult

Quantity = Literal["min-deflection", "amplitude"]


def fig2(r: SweepResult, path: str | Path, quantity: Quantity = "min-deflection") -> Path:
    """Three panels: the response of both sweep directions, coloured by the RMS of q1
    (nm) and by RMS(q2)/RMS(q1) and RMS(q3)/RMS(q1) (log scale). Writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    f_khz = r.drive_frequency_hz / 1e3
    if quantity == "min-deflection":
        yv = r.u.min(axis=1) * r.nm_per_unit
        ylabel = "minimum deflection (nm)"
    elif quantity == "amplitude":
        yv = r.amplitude * r.nm_per_unit
        ylabel = "amplitude (nm)"
    else:
        raise ValueError(f"quantity must be min-deflection or amplitude, got {quantity!r}")
    colours = [
        (r.rms_q[:, 0] * r.nm_per_unit, "RMS(q1) (nm)", None),
        (r.ratio(2), "RMS(q2) / RMS(q1)", "log"),
        (r.ratio(3), "RMS(q3) / RMS(q1)", "log"),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5), sharey=True, constrained_layout=True)
    params = r.params
    fig.suptitle(
        f"{params.preset}: K2 = {params.K[1]:g}, K3 = {params.K[2]:g}, y = {r.y:g} "
        f"(f0 = {r.f0_hz / 1e3:g} kHz, gap = {r.nm_per_unit:g} nm)"
    )
    for ax, (c, label, scale) in zip(axes, colours, strict=True):
        norm = None
        if scale == "log":
            pos = c[c > 0]
            norm = LogNorm(vmin=max(pos.min(), 1e-6), vmax=pos.max()) if pos.size else None
        for d, marker, name in ((FORWARD, ">", "forward"), (BACKWARD, "<", "backward")):
            sel = r.direction == d
            if not sel.any():
                continue
            ax.plot(f_khz[sel], yv[sel], lw=0.6, color="0.6", zorder=1)
            sc = ax.scatter(
                f_khz[sel],
                yv[sel],
                c=c[sel],
                s=14,
                marker=marker,
                cmap="viridis",
                norm=norm,
                zorder=2,
                label=name,
            )
        fig.colorbar(sc, ax=ax, label=label)
        ax.set_xlabel("drive frequency (kHz)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(ylabel)
    axes[0].legend(loc="best", fontsize=8)
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
