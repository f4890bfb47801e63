"""``afm eval``: a model's forecast skill and mode flags on conditions it never saw,
beside the baselines, calibrated the same way on the same data.

Conditions (each a simulated sweep forward and backward, coarse steps of 0.002 in Omega
with a fine stretch of 1e-4 steps across the 17:1 internal resonance so that mode 3 has
enough positive steps):

- (a) ``d1_heldout``: dataset1 at y = 0.0063 at frequencies between the training ones;
- (b) ``d2``: dataset2 (the paper's other material) at y = 0.0062;
- (c) ``d1_other_y``: dataset1 at y = 0.0026, an excitation amplitude not trained on;
- any sweep file written by ``afm sim sweep`` (``--sweep FILE``).

Calibration data (the probes are fitted here, never on an evaluation condition):
``dataset1``: the training sweeps' conditions (dataset1 at y = 0.0063, 0.0041, 0.0031,
training frequencies); ``geometries``: those plus a third geometry between the two
materials (K2 = 38.74, K3 = 297) at y = 0.0063 and 0.0041, so that dataset2 stays a
geometry the calibration never saw.

Noise: white photodetector noise of 0, 0.5 and 2 % of a one-gap sine's RMS (7.07 nm),
as it reaches the featurizer's windows (:func:`afm_core.model.data.featurizer_noise`), with
the probes calibrated at the same noise. From one period (k = 1) and from k consecutive
periods: the QRNN carries its state across them and averages its features, the harmonic
baseline averages its complex DFT coefficients (its best use of k periods).

Forecast skill = 1 - NRMSE(model) / NRMSE(persistence), persistence = "the next period
is a copy of this one", NRMSE = RMSE of u over the peak-to-peak of u, against the
noise-free next period; one period ahead and rolled three periods ahead, on the
transient periods after each frequency step and on steady orbits.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from afm_core.config import UserError, input_file, output_folder
from afm_core.model import flags as fl
from afm_core.model.data import channels, featurizer_noise
from afm_core.model.predictor import Predictor
from afm_core.sim.params import SimParams, preset
from afm_core.sim.sweep import SweepResult, run_sweep, sweep_omegas
from afm_core.sim.truth import ModeRule

ONE_GAP_RMS_NM = 7.07  # RMS of a sine of one gap (10 nm) amplitude: the noise unit
NOISE_PERCENT = (0.0, 0.5, 2.0)
GEOMETRY3 = {"K": (1.0, 38.739, 297.0)}  # between dataset1 and dataset2


@dataclass(frozen=True)
class Condition:
    """A simulated sweep: a preset, its drive amplitude, optional overrides, the grid."""

    name: str
    description: str
    preset: str
    y: float
    overrides: dict = field(default_factory=dict)
    coarse: tuple[float, float, float] = (0.97, 1.07, 0.002)
    fine_step: float = 1e-4
    fine_halfwidth: float = 0.004
    offset: float = 0.0  # shift of the whole grid (held-out frequencies)

    def params(self) -> SimParams:
        base = preset(self.preset)
        return base.model_copy(update={"y": self.y, **self.overrides})

    def omegas(self) -> np.ndarray:
        p = self.params()
        centre = float(np.sqrt(p.K[2]) / 17) + 0.0005  # the 17:1 peak, hardened a little
        coarse = sweep_omegas(*self.coarse)
        half = self.fine_halfwidth
        fine = sweep_omegas(centre - half, centre + half, self.fine_step)
        grid = np.union1d(np.round(coarse, 6), np.round(fine, 6)) + self.offset
        return grid

    def key(self, points: int, transient: int) -> str:
        text = json.dumps([asdict(self), points, transient], sort_keys=True, default=str)
        return hashlib.sha1(text.encode()).hexdigest()[:12]


EVAL_CONDITIONS = (
    Condition(
        "d1_heldout",
        "(a) dataset1 y=0.0063, held-out frequencies",
        "dataset1",
        0.0063,
        offset=0.001,
        fine_step=2e-4,
    ),
    Condition("d2", "(b) dataset2 y=0.0062 (other material)", "dataset2", 0.0062),
    Condition("d1_other_y", "(c) dataset1 y=0.0026 (other drive amplitude)", "dataset1", 0.0026),
)
CAL_DATASET1 = tuple(
    Condition(
        f"cal_d1_y{y:g}", f"dataset1 y={y:g}, training frequencies", "dataset1", y, fine_step=2e-4
    )
    for y in (0.0063, 0.0041, 0.0031)
)
CAL_GEOMETRIES = CAL_DATASET1 + tuple(
    Condition(
        f"cal_g3_y{y:g}",
        f"K=(1, 38.739, 297) y={y:g}",
        "dataset1",
        y,
        overrides=GEOMETRY3,
        fine_step=2e-4,
    )
    for y in (0.0063, 0.0041)
)
CALIBRATIONS = {"dataset1": CAL_DATASET1, "geometries": CAL_GEOMETRIES}


def simulate(
    c: Condition,
    points: int,
    transient: int = 8,
    cache: Path | None = None,
    progress: Callable[[str, int], Callable[[int], None] | None] = lambda label, n: None,
) -> SweepResult:
    """The condition's sweep (forward then backward), cached in ``cache`` by content."""
    path = cache / f"{c.name}-{c.key(points, transient)}.npz" if cache else None
    if path is not None and path.exists():
        return SweepResult.load(path)
    omegas = c.omegas()
    r = run_sweep(
        c.params(),
        omegas,
        "both",
        points,
        progress=progress(c.name, 2 * omegas.size),
        transient_periods=transient,
    )
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        r.save(path)
    return r


def steady_windows(r: SweepResult) -> np.ndarray:
    """float32 (S, N, 2): every step's steady orbit as the featurizer sees it (u nm, u-dot nm/s)."""
    p = r.params
    return channels(r.q, r.qdot, p.gap_nm, p.omega0_rad_s)


def noisy_runs(clean: np.ndarray, k: int, noise_nm: float, rng: np.random.Generator) -> np.ndarray:
    """(S, k, N, 2): k consecutive periods of each steady orbit with independent noise."""
    runs = np.repeat(clean[:, None], k, axis=1)
    if noise_nm > 0:
        runs = runs + featurizer_noise(runs.shape[:-1], noise_nm, rng)
    return runs


def run_cells(pred: Predictor, runs: np.ndarray, batch: int = 256) -> np.ndarray:
    """Last-layer cells (S, k, N, m) of k consecutive windows, state carried along a run."""
    out = []
    for i in range(0, runs.shape[0], batch):
        part = runs[i : i + batch]
        state = None
        cells = []
        for j in range(part.shape[1]):
            step = pred(part[:, j], state)
            state = step.state
            cells.append(step.cells)
        out.append(np.stack(cells, axis=1))
    return np.concatenate(out)


@dataclass
class Labelled:
    """Features of every source for a set of runs, with the truth."""

    features: dict[str, np.ndarray]
    active: np.ndarray  # bool (R, 2)
    omega: np.ndarray
    direction: np.ndarray
    ratio: np.ndarray  # (R, 2)

    @staticmethod
    def concat(parts: list[Labelled]) -> Labelled:
        return Labelled(
            {s: np.concatenate([p.features[s] for p in parts]) for s in parts[0].features},
            np.concatenate([p.active for p in parts]),
            np.concatenate([p.omega for p in parts]),
            np.concatenate([p.direction for p in parts]),
            np.concatenate([p.ratio for p in parts]),
        )


def labelled(
    pred: Predictor,
    r: SweepResult,
    k: int,
    noise_nm: float,
    rule: ModeRule,
    rng: np.random.Generator,
) -> Labelled:
    runs = noisy_runs(steady_windows(r), k, noise_nm, rng)
    feats = fl.run_features(runs, run_cells(pred, runs))
    ratio = np.stack([r.ratio(2), r.ratio(3)], axis=1)
    return Labelled(feats, rule.active(r.rms_q), r.omega, r.direction, ratio)


# --- forecast skill --------------------------------------------------------------------


def forecast_skill(
    pred: Predictor, r: SweepResult, noise_nm: float, rng: np.random.Generator, ahead: int
) -> dict[str, float]:
    """NRMSE of the model's rolled forecast ``ahead`` periods after every transient period
    (and every steady orbit) and of persistence, against the noise-free future."""
    p = r.params
    steady = steady_windows(r)  # (S, N, 2)
    K = r.transient_q.shape[1]
    trans = channels(r.transient_q, r.transient_qdot, p.gap_nm, p.omega0_rad_s)  # (S, K, N, 2)
    seq = np.concatenate([trans, np.repeat(steady[:, None], ahead + 1, axis=1)], axis=1)
    out = {}
    # every other transient period: the same statistics at half the cost
    for name, starts in (("transient", range(0, K, 2)), ("steady", [K])):
        x = np.concatenate([seq[:, s] for s in starts])
        future = np.concatenate(
            [seq[:, s + 1 : s + 1 + ahead].reshape(seq.shape[0], -1, 2) for s in starts]
        )
        xn = x + featurizer_noise(x.shape[:-1], noise_nm, rng) if noise_nm else x
        model = np.concatenate(
            [pred.next_period(xn[i : i + 512], ahead) for i in range(0, len(xn), 512)]
        )
        persist = np.tile(xn, (1, ahead, 1))
        ptp = np.ptp(x[..., 0], axis=1).mean()
        m_err = float(np.sqrt(np.mean((model[..., 0] - future[..., 0]) ** 2)) / ptp)
        p_err = float(np.sqrt(np.mean((persist[..., 0] - future[..., 0]) ** 2)) / ptp)
        out[f"{name}_nrmse"] = m_err
        out[f"{name}_persistence_nrmse"] = p_err
        out[f"{name}_skill"] = 1 - m_err / p_err if p_err > 0 else float("nan")
    return out


# --- the whole evaluation --------------------------------------------------------------


@dataclass
class EvalConfig:
    noise_percent: tuple[float, ...] = NOISE_PERCENT
    k_periods: int = 8
    rule: ModeRule = field(default_factory=ModeRule)
    seed: int = 0
    transient: int = 8


def flag_results(cal: fl.FlagSet, test: Labelled) -> dict:
    probs = cal.probabilities(test.features)
    flags = cal.flags(probs)
    return {
        str(mode): {
            src: fl.scores(probs[mode][src], flags[mode][src], test.active[:, i])
            for src in probs[mode]
        }
        for i, mode in enumerate(fl.MODES)
    }


def calibrate_flags(
    pred: Predictor,
    sweeps: list[SweepResult],
    noise_nm: float,
    k: int,
    rule: ModeRule,
    name: str,
    rng: np.random.Generator,
) -> fl.FlagSet:
    """Probes for every source fitted on ``sweeps`` at the given noise and k."""
    cal = Labelled.concat([labelled(pred, r, k, noise_nm, rule, rng) for r in sweeps])
    return fl.calibrate(
        cal.features, cal.active, rule.describe(), k_periods=k, calibration_data=name
    )


def evaluate(
    pred: Predictor,
    cfg: EvalConfig,
    conditions: dict[str, SweepResult],
    calibration_sweeps: dict[str, dict[str, SweepResult]],
    log: Callable[[str], None] = print,
    progress: Callable[[str, int], Callable[[int], None] | None] = lambda label, n: None,
    keep: dict[str, fl.FlagSet] | None = None,
) -> dict:
    """Flags (every calibration x noise x k) and forecast skill on every condition.

    calibration_sweeps: calibration name -> {sweep name: sweep}; a sweep shared by two
    calibrations is featurised once per noise and k. keep: filled with the fitted flag
    sets by tag (``noise0.5_k1_cal-geometries``), for the figures and the manifest.
    """
    rng = np.random.default_rng(cfg.seed)
    rule = cfg.rule
    result: dict = {"rule": rule.describe(), "flags": {}, "forecast": {}, "calibrations": {}}
    ks = sorted({1, cfg.k_periods})
    cal_names = sorted({n for sweeps in calibration_sweeps.values() for n in sweeps})
    all_cal = {n: r for sweeps in calibration_sweeps.values() for n, r in sweeps.items()}
    bar = progress("eval", len(cfg.noise_percent) * (len(ks) + 1))
    for pct in cfg.noise_percent:
        noise_nm = pct / 100 * ONE_GAP_RMS_NM
        for k in ks:
            tests = {n: labelled(pred, r, k, noise_nm, rule, rng) for n, r in conditions.items()}
            cal_feats = {n: labelled(pred, all_cal[n], k, noise_nm, rule, rng) for n in cal_names}
            for cal_name, sweeps in calibration_sweeps.items():
                cal = Labelled.concat([cal_feats[n] for n in sweeps])
                fset = fl.calibrate(
                    cal.features,
                    cal.active,
                    rule.describe(),
                    k_periods=k,
                    calibration_data=cal_name,
                )
                tag = f"noise{pct:g}_k{k}_cal-{cal_name}"
                if keep is not None:
                    keep[tag] = fset
                result["flags"][tag] = {n: flag_results(fset, t) for n, t in tests.items()}
                result["calibrations"][tag] = {
                    "sweeps": list(sweeps),
                    "positives": [int(x) for x in cal.active.sum(axis=0)],
                    "n": len(cal.active),
                }
                log(f"flags {tag}: " + summary_line(result["flags"][tag]))
            if bar:
                bar(1)
        for n, r in conditions.items():
            if r.transient_q.shape[1] == 0:
                continue
            result["forecast"][f"noise{pct:g}_{n}"] = {
                f"{a}_ahead": forecast_skill(pred, r, noise_nm, rng, a) for a in (1, 3)
            }
        if bar:
            bar(1)
    return result


def summary_line(per_condition: dict) -> str:
    parts = []
    for n, modes in per_condition.items():
        for mode, srcs in modes.items():
            q, h = srcs["qrnn"], srcs["harmonic"]
            parts.append(
                f"{n} m{mode} qrnn {q['f1']:.2f}/{q['auc']:.2f} harm {h['f1']:.2f}/{h['auc']:.2f}"
            )
    return "; ".join(parts)


# --- several models (training seeds), the model card -----------------------------------


def aggregate(results: list[dict]) -> dict:
    """Mean and spread (sample std) over models of every number in their results."""

    def walk(items: list):
        first = items[0]
        if isinstance(first, dict):
            return {k: walk([it[k] for it in items]) for k in first if all(k in it for it in items)}
        if isinstance(first, (int, float)) and not isinstance(first, bool):
            a = np.asarray(items, float)
            ok = a[~np.isnan(a)]
            return {
                "mean": float(ok.mean()) if ok.size else float("nan"),
                "std": float(ok.std(ddof=1)) if ok.size > 1 else 0.0,
                "min": float(ok.min()) if ok.size else float("nan"),
                "max": float(ok.max()) if ok.size else float("nan"),
            }
        return first

    return walk(results)


CARD_CASES = (("one period, 0.5 % noise", 0.5, 1), ("k periods, 2 % noise", 2.0, None))
CARD_SOURCES = ("qrnn", "qrnn_mean", "qrnn_unit", "harmonic", "ptp")


def card(agg: dict, k: int, calibration: str = "geometries") -> dict:
    """The model card's flag table and its targets, from aggregated results: per case,
    condition and mode, the F1 (mean, spread) of every source, and whether the QRNN
    probe reached the best harmonic baseline and beat the peak-to-peak control."""
    rows = []
    for label, pct, kk in CARD_CASES:
        kk = kk or k
        tag = f"noise{pct:g}_k{kk}_cal-{calibration}"
        if tag not in agg["flags"]:
            continue
        for cond, modes in agg["flags"][tag].items():
            for mode, srcs in modes.items():
                row = {
                    "case": label,
                    "tag": tag,
                    "condition": cond,
                    "mode": int(mode),
                    "positives": srcs["qrnn"]["positives"]["mean"],
                    "f1_all_positive": srcs["qrnn"]["f1_all_positive"]["mean"],
                }
                for s in CARD_SOURCES:
                    row[f"{s}_f1"] = srcs[s]["f1"]["mean"]
                    row[f"{s}_f1_std"] = srcs[s]["f1"]["std"]
                    row[f"{s}_auc"] = srcs[s]["auc"]["mean"]
                row["qrnn_at_or_above_harmonic"] = bool(row["qrnn_f1"] >= row["harmonic_f1"])
                row["qrnn_above_ptp"] = bool(row["qrnn_f1"] > row["ptp_f1"])
                rows.append(row)
    return {"calibration": calibration, "rows": rows}


def default_sources(agg: dict, calibration: str = "geometries", tag: str = "noise0.5_k1") -> dict:
    """Per mode the source (qrnn or harmonic) with the higher mean held-out F1 over the
    conditions the calibration never saw ((b) and (c)), one period at 0.5 % noise."""
    flags = agg["flags"][f"{tag}_cal-{calibration}"]
    unseen = [c for c in flags if c != "d1_heldout"] or list(flags)
    out = {}
    for mode in ("2", "3"):
        f1s = {
            s: float(np.nanmean([flags[c][mode][s]["f1"]["mean"] for c in unseen]))
            for s in ("qrnn", "harmonic")
        }
        out[mode] = better_source(f1s)
    return out


def better_source(f1s: dict[str, float]) -> str:
    """The source with the higher held-out F1; the QRNN's on a tie."""
    return max(f1s, key=lambda s: (f1s[s], s == "qrnn"))


def ablation(agg: dict, k: int) -> list[dict]:
    """Each lever's held-out F1 and AUC (mean over (b) and (c), the conditions no
    calibration saw) at 0.5 % and 2 % noise: the flag feature, the calibration data, and
    one period against k."""
    rows = []

    def mean_over(tag: str, src: str, mode: str, what: str) -> float:
        flags = agg["flags"].get(tag)
        if flags is None:
            return float("nan")
        unseen = [c for c in flags if c != "d1_heldout"]
        return float(np.nanmean([flags[c][mode][src][what]["mean"] for c in unseen]))

    levers = [
        ("feature", f"cal-geometries k1 source={s}", "k1", "geometries", s) for s in CARD_SOURCES
    ]
    levers += [
        ("calibration", f"cal-{c} k1 source=qrnn", "k1", c, "qrnn")
        for c in ("dataset1", "geometries")
    ]
    levers += [
        ("periods", f"cal-geometries k{kk} source={s}", f"k{kk}", "geometries", s)
        for kk in sorted({1, k})
        for s in ("qrnn", "harmonic")
    ]
    for lever, setting, kk, cal, src in levers:
        row = {"lever": lever, "setting": setting}
        for pct in (0.5, 2.0):
            tag = f"noise{pct:g}_{kk}_cal-{cal}"
            for mode in ("2", "3"):
                row[f"f1_m{mode}_noise{pct:g}"] = mean_over(tag, src, mode, "f1")
                row[f"auc_m{mode}_noise{pct:g}"] = mean_over(tag, src, mode, "auc")
        rows.append(row)
    return rows


def ablation_markdown(rows: list[dict]) -> str:
    lines = [
        "| lever | setting | mode 2 F1 (AUC), 0.5 % | mode 3 F1 (AUC), 0.5 % "
        "| mode 2 F1 (AUC), 2 % | mode 3 F1 (AUC), 2 % |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        cells = [
            f"{r[f'f1_m{m}_noise{p}']:.2f} ({r[f'auc_m{m}_noise{p}']:.2f})"
            for p in ("0.5", "2")
            for m in ("2", "3")
        ]
        lines.append(f"| {r['lever']} | {r['setting']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def card_markdown(c: dict) -> str:
    lines = [
        "| case | condition | mode | positives | all-positive F1 | QRNN probe F1 (AUC) "
        "| mean-abs-c probe F1 | best unit F1 | harmonic F1 (AUC) | peak-to-peak F1 "
        "| QRNN >= harmonic |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in c["rows"]:
        lines.append(
            f"| {r['case']} | {r['condition']} | {r['mode']} | {r['positives']:.0f} "
            f"| {r['f1_all_positive']:.2f} "
            f"| {r['qrnn_f1']:.2f} ± {r['qrnn_f1_std']:.2f} ({r['qrnn_auc']:.2f}) "
            f"| {r['qrnn_mean_f1']:.2f} | {r['qrnn_unit_f1']:.2f} "
            f"| {r['harmonic_f1']:.2f} ± {r['harmonic_f1_std']:.2f} ({r['harmonic_auc']:.2f}) "
            f"| {r['ptp_f1']:.2f} | {'yes' if r['qrnn_at_or_above_harmonic'] else 'no'} |"
        )
    return "\n".join(lines)


# --- figures ---------------------------------------------------------------------------


def plot_all(
    pred: Predictor,
    fset: fl.FlagSet,
    conditions: dict[str, SweepResult],
    out: Path,
    noise_nm: float,
) -> list[Path]:
    """The paper's Fig. 5 (forecast in the phase plane), Fig. 6a (hidden-unit map across
    frequency) and Fig. 3c/f (flag probabilities against the modal truth)."""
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
            for d, style in ((1, "-"), (-1, ":")):
                sel = order[r.direction[order] == d]
                b.semilogy(r.omega[sel], r.ratio(mode)[sel], style, color="k", lw=0.8)
            thr = (ModeRule().mode2_ratio, ModeRule().mode3_ratio)[col]
            b.axhline(thr, color="k", lw=0.5, ls="--")
            b.set_ylabel(f"RMS(q{mode})/RMS(q1)")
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


def resample_sweep(r: SweepResult, points: int) -> SweepResult:
    """A sweep at another number of points a period (FFT resampling of periodic orbits)."""
    if r.points_per_period == points:
        return r
    from dataclasses import replace

    from scipy.signal import resample

    def rs(a: np.ndarray) -> np.ndarray:
        return resample(a, points, axis=-1) if a.size else np.zeros((*a.shape[:-1], points))

    q, qdot = rs(r.q), rs(r.qdot)
    return replace(
        r,
        q=q,
        qdot=qdot,
        u=q.sum(axis=1),
        udot=qdot.sum(axis=1),
        transient_q=rs(r.transient_q),
        transient_qdot=rs(r.transient_qdot),
        points_per_period=points,
    )


# --- drivers: afm train's calibration and afm eval -------------------------------------


def cache_dir() -> Path:
    """Where simulated evaluation sweeps are kept ($AFM_CACHE, else ~/.cache/modewatch)."""
    import os

    return Path(os.environ.get("AFM_CACHE", Path.home() / ".cache" / "modewatch")) / "sweeps"


def load_sweep(path: str | Path) -> SweepResult:
    """A sweep file of ``afm sim sweep``; UserError if ``path`` is not one."""
    input_file(path, "a sweep (.npz of afm sim sweep)", ".npz")
    try:
        if not zipfile.is_zipfile(path):
            raise ValueError("not an .npz archive")
        return SweepResult.load(path)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        why = str(exc).split(". ")[0].strip() or type(exc).__name__
        raise UserError(
            f"{path}: not a sweep of afm sim sweep ({why}); make one with afm sim sweep --out"
        ) from None


def sweeps_for(conditions, points: int, transient: int, cache: Path | None, progress):
    return {c.name: simulate(c, points, transient, cache, progress) for c in conditions}


def calibrate_model(
    pred: Predictor,
    cache: Path | None = None,
    noise_percent: float = 0.5,
    calibration: str = "geometries",
    progress=lambda label, n: None,
    log: Callable[[str], None] = print,
    seed: int = 0,
) -> dict:
    """The manifest's ``flags``: probes fitted on ``calibration`` at one period and the
    training noise, with each mode's default source the one (QRNN probe or harmonic
    baseline) with the higher F1 on (b) and (c), conditions the calibration never saw."""
    rule = ModeRule()
    rng = np.random.default_rng(seed)
    noise_nm = noise_percent / 100 * ONE_GAP_RMS_NM
    cal = sweeps_for(CALIBRATIONS[calibration], pred.points, 0, cache, progress)
    fset = calibrate_flags(pred, list(cal.values()), noise_nm, 1, rule, calibration, rng)
    unseen = sweeps_for(EVAL_CONDITIONS[1:], pred.points, 0, cache, progress)
    held = {
        n: flag_results(fset, labelled(pred, r, 1, noise_nm, rule, rng)) for n, r in unseen.items()
    }
    for mode in fl.MODES:
        f1s = {
            s: float(np.nanmean([held[c][str(mode)][s]["f1"] for c in held]))
            for s in ("qrnn", "harmonic")
        }
        fset.default_source[mode] = better_source(f1s)
        log(
            f"mode {mode}: held-out F1 qrnn {f1s['qrnn']:.2f}, harmonic {f1s['harmonic']:.2f} "
            f"-> alerts from {fset.default_source[mode]}"
        )
    d = fset.to_dict()
    d["noise_percent"] = noise_percent
    d["held_out_check"] = held
    return d


def run_eval(
    models: list[str | Path],
    out: Path,
    sweep_files: list[Path] = (),
    cfg: EvalConfig | None = None,
    cache: Path | None = None,
    progress=lambda label, n: None,
    log: Callable[[str], None] = print,
    update_manifest: bool = False,
) -> dict:
    """Evaluate one or more models (e.g. training seeds) on the built-in conditions and
    the given sweep files; writes eval.json and the figures of the first model to out."""
    from afm_core.model import export

    cfg = cfg or EvalConfig()
    # every input read before the first simulation and the output folder
    sweeps = {Path(f).stem: load_sweep(f) for f in sweep_files}
    preds = [Predictor.load(m) for m in models]
    points = preds[0].points
    if any(p.points != points for p in preds):
        raise UserError("models to be aggregated must read the same points per period")
    out = output_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    conds = sweeps_for(EVAL_CONDITIONS, points, cfg.transient, cache, progress)
    for name, r in sweeps.items():
        conds[name] = resample_sweep(r, points)
    cals = {name: sweeps_for(cs, points, 0, cache, progress) for name, cs in CALIBRATIONS.items()}
    per_model, fitted = [], []
    for path, pred in zip(models, preds, strict=True):
        log(f"evaluating {path}")
        fitted.append({})
        per_model.append(evaluate(pred, cfg, conds, cals, log, progress, keep=fitted[-1]))
    agg = aggregate(per_model)
    result = {
        "models": [str(m) for m in models],
        "rule": cfg.rule.describe(),
        "noise_unit": f"percent of a one-gap sine's RMS ({ONE_GAP_RMS_NM} nm), white, per "
        "sample at 250 MS/s, through the featurizer's Savitzky-Golay filters",
        "k_periods": cfg.k_periods,
        "conditions": {
            n: next((c.description for c in EVAL_CONDITIONS if c.name == n), n) for n in conds
        },
        "calibrations": {n: [c.description for c in cs] for n, cs in CALIBRATIONS.items()},
        "aggregate": agg,
        "per_model": per_model,
    }
    result["card"] = card(agg, cfg.k_periods)
    result["card_dataset1_calibration"] = card(agg, cfg.k_periods, "dataset1")
    result["default_sources"] = default_sources(agg)
    result["ablation"] = ablation(agg, cfg.k_periods)
    (out / "eval.json").write_text(json.dumps(result, indent=1, default=float) + "\n")
    (out / "card.md").write_text(
        "Calibration on several geometries, scored on conditions it never saw:\n\n"
        + card_markdown(result["card"])
        + "\n\nCalibration on dataset1 alone:\n\n"
        + card_markdown(result["card_dataset1_calibration"])
        + "\n\nAblation (mean over (b) and (c)):\n\n"
        + ablation_markdown(result["ablation"])
        + "\n"
    )
    # the manifest's calibration (one period, the training noise, several geometries):
    # taken from the evaluation when it ran that case, fitted here otherwise
    tag, noise_nm = "noise0.5_k1_cal-geometries", 0.5 / 100 * ONE_GAP_RMS_NM
    rng = np.random.default_rng(cfg.seed)
    sets = [
        f.get(tag)
        or calibrate_flags(
            p, list(cals["geometries"].values()), noise_nm, 1, cfg.rule, "geometries", rng
        )
        for p, f in zip(preds, fitted, strict=True)
    ]
    first, fset = preds[0], sets[0]
    figures = plot_all(first, fset, conds, out, noise_nm)
    log("wrote " + ", ".join(str(p) for p in [out / "eval.json", out / "card.md", *figures]))
    if update_manifest:
        for path, flags in zip(models, sets, strict=True):
            module, manifest = export.load(path)
            manifest["card"] = {
                "evaluated_with": [str(m) for m in models],
                "rule": cfg.rule.describe(),
                "flags": result["card"]["rows"],
                "flags_dataset1_calibration": result["card_dataset1_calibration"]["rows"],
                "forecast": agg["forecast"],
                "default_sources": result["default_sources"],
                "ablation": result["ablation"],
            }
            flags.default_source = {int(m): s for m, s in result["default_sources"].items()}
            manifest["flags"] = {**flags.to_dict(), "noise_percent": 0.5}
            export.save(module, path, manifest)
    return result
