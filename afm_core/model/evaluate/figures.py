"""The evaluation's figures (matplotlib, imported when they are drawn): the paper's Fig. 5,
Fig. 6a and Fig. 3c/f for one model and one fitted flag set."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from afm_core.model import flags as fl
from afm_core.model.data import channels
from afm_core.model.evaluate.conditions import noisy_runs, steady_windows
from afm_core.model.evaluate.scoring import run_cells
from afm_core.model.predictor import Predictor
from afm_core.sim.sweep import SweepResult
from afm_core.sim.truth import TruthRule, default_rule


def plot_all(
    pred: Predictor,
    fset: fl.FlagSet,
    conditions: dict[str, SweepResult],
    out: Path,
    noise_nm: float,
    rule: TruthRule | None = None,
) -> list[Path]:
    """The paper's Fig. 5 (forecast in the phase plane), Fig. 6a (hidden-unit map across
    frequency) and Fig. 3c/f (flag probabilities against the truth rule's score)."""
    rule = rule or default_rule()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(1)
    paths = []
    first = next(iter(conditions.values()))
    # Fig. 5: a transient period where mode 2 is active, its forecast and the truth
    p = first.params
    ratio2 = first.ratio(2)
    s = int(np.argmax(ratio2))
    trans = channels(first.transient_q, first.transient_qdot, p.gap_nm, p.omega0_rad_s)
    if trans.shape[1] >= 2:
        x, truth = trans[s, 0], trans[s, 1]
    else:
        x = truth = steady_windows(first)[s]
    xn = noisy_runs(x[None], 1, noise_nm, rng)[0, 0]
    fc = pred.next_period(xn[None], 1)[0]
    fig, ax = plt.subplots(figsize=(5.5, 5), constrained_layout=True)
    ax.plot(xn[:, 0], xn[:, 1] / 1e6, color="0.7", lw=1, label="input period (noisy)")
    ax.plot(truth[:, 0], truth[:, 1] / 1e6, "k", lw=1.5, label="next period (truth)")
    ax.plot(fc[:, 0], fc[:, 1] / 1e6, "r--", lw=1.2, label="QRNN rolled forecast")
    ax.set_xlabel("u (nm)")
    ax.set_ylabel("du/dt (mm/s)")
    ax.set_title(f"forecast in the phase plane, Ω = {first.omega[s]:.4f}")
    ax.legend(fontsize=8)
    paths.append(out / "phase_plane.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # Fig. 6a: mean |c_t| of every last-layer unit across the forward sweep
    fwd = first.direction > 0
    runs = noisy_runs(steady_windows(first)[fwd], 1, noise_nm, rng)
    act = fl.qrnn_features(run_cells(pred, runs)[:, 0])  # (S, m)
    order = np.asarray(fset.selected_units(2, act.shape[1]))
    fig, ax = plt.subplots(
        2,
        1,
        figsize=(8, 6),
        sharex=True,
        constrained_layout=True,
        gridspec_kw={"height_ratios": [3, 1]},
    )
    w = first.omega[fwd]
    im = ax[0].imshow(
        act[:, order].T,
        aspect="auto",
        origin="lower",
        extent=[w[0], w[-1], 0, act.shape[1]],
        cmap="viridis",
    )
    fig.colorbar(im, ax=ax[0], label="mean |c_t|")
    ax[0].set_ylabel("unit, all layers (by mode-2 probe weight)")
    ax[1].semilogy(w, first.ratio(2)[fwd], label="RMS(q2)/RMS(q1)")
    ax[1].semilogy(w, first.ratio(3)[fwd], label="RMS(q3)/RMS(q1)")
    ax[1].set_xlabel("Ω")
    ax[1].legend(fontsize=8)
    ax[0].set_title("hidden-unit activation across frequency (forward sweep)")
    paths.append(out / "hidden_map.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # Fig. 3c/f: probabilities of every source against the truth, per condition and mode
    names = list(conditions)
    fig, axes = plt.subplots(
        len(names), 2, figsize=(11, 3 * len(names)), squeeze=False, constrained_layout=True
    )
    for row, name in enumerate(names):
        r = conditions[name]
        runs = noisy_runs(steady_windows(r), 1, noise_nm, rng)
        feats = fl.run_features(runs, run_cells(pred, runs))
        probs = fset.probabilities(feats)
        order = np.lexsort((r.omega, -r.direction))
        for col, mode in enumerate(fl.MODES):
            a = axes[row, col]
            for d, style in ((1, "-"), (-1, ":")):
                sel = order[r.direction[order] == d]
                for src, colr in (("qrnn", "C3"), ("harmonic", "C0"), ("ptp", "C7")):
                    a.plot(
                        r.omega[sel],
                        probs[mode][src][sel],
                        style,
                        color=colr,
                        lw=1,
                        label=f"{src} {'fwd' if d > 0 else 'bwd'}",
                    )
            b = a.twinx()
            score = np.maximum(rule.score(r)[:, col], 1e-12)
            for d, style in ((1, "-"), (-1, ":")):
                sel = order[r.direction[order] == d]
                b.semilogy(r.omega[sel], score[sel], style, color="k", lw=0.8)
            b.axhline(rule.thresholds()[col], color="k", lw=0.5, ls="--")
            b.set_ylabel(f"truth score, mode {mode}")
            a.set_ylim(-0.05, 1.05)
            a.set_ylabel(f"P(mode {mode})")
            a.set_title(f"{name}: mode {mode}")
            if row == 0 and col == 0:
                a.legend(fontsize=6, ncol=2)
        axes[row, 0].set_xlabel("Ω")
        axes[row, 1].set_xlabel("Ω")
    paths.append(out / "flags_vs_truth.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
