"""The truth rules drawn along sweeps: the old RMS ratio and the modal amplification."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from afm_core.sim.sweep import FORWARD, SweepResult
from afm_core.sim.truth import ModeRule, ResonanceRule, _spans

OLD_COLOUR, NEW_COLOUR = "tab:orange", "tab:blue"


def truth_figure(
    sweeps: Sequence[tuple[str, SweepResult]],
    path: str | Path,
    old: ModeRule | None = None,
    new: ResonanceRule | None = None,
    direction: int = FORWARD,
    dpi: int = 90,
) -> Path:
    """One row a sweep, one column a mode (2, 3): the old rule's RMS(q_i)/RMS(q1) (left
    axis) and the new rule's amplification A_i (right axis) against Omega along the
    steps of ``direction``, each with its threshold; the steps each rule counts active
    are shaded (new: blue, full height; old: orange, the bottom strip). Writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    old, new = old or ModeRule(), new or ResonanceRule()
    fig, axes = plt.subplots(
        len(sweeps), 2, figsize=(11, 2.9 * len(sweeps)), squeeze=False, constrained_layout=True
    )
    for row, (label, r) in zip(axes, sweeps, strict=True):
        sel = np.flatnonzero(r.direction == direction)
        w = r.omega[sel]
        ratio, score = old.score(r)[sel], new.score(r)[sel]
        act_old, act_new = old.active_steps(r)[sel], new.active_steps(r)[sel]
        for m, ax in enumerate(row):
            half = np.median(np.diff(w)) / 2 if w.size > 1 else 1e-4
            for lo, hi in _spans(w, act_new[:, m]):
                ax.axvspan(lo - half, hi + half, color=NEW_COLOUR, alpha=0.15, lw=0)
            for lo, hi in _spans(w, act_old[:, m]):
                ax.axvspan(lo - half, hi + half, ymax=0.06, color=OLD_COLOUR, alpha=0.8, lw=0)
            ax.semilogy(w, ratio[:, m], ".-", ms=2.5, lw=0.8, color=OLD_COLOUR)
            ax.axhline(old.thresholds()[m], color=OLD_COLOUR, ls="--", lw=0.8)
            ax.set_ylabel(f"RMS(q{m + 2}) / RMS(q1)", color=OLD_COLOUR)
            tw = ax.twinx()
            pos = np.where(score[:, m] > 0, score[:, m], np.nan)  # 0: no force harmonics
            tw.semilogy(w, pos, ".-", ms=2.5, lw=0.8, color=NEW_COLOUR)
            tw.axhline(new.thresholds()[m], color=NEW_COLOUR, ls="--", lw=0.8)
            tw.set_ylabel(f"amplification A{m + 2}", color=NEW_COLOUR)
            ax.set_title(f"{label}: mode {m + 2} ({'6' if m == 0 else '17'}:1)", fontsize=10)
            ax.set_xlabel("drive frequency Omega = f / f0")
            ax.grid(alpha=0.3, which="major")
    fig.suptitle(
        "truth along the forward sweep: old ratio rule (orange, cut dashed; orange strip = "
        "active) vs resonance rule (blue; shaded = active)",
        fontsize=10,
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
