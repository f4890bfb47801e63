"""The model card, from the aggregated scores: the flag table (per case, condition and mode
every source's F1, and whether the QRNN probe reached the harmonic baseline), each mode's
default alert source, the ablation of the levers, and card.md, their markdown. (Not
``card.py``: the package re-exports the function :func:`card`, which would shadow it.)"""

from __future__ import annotations

import numpy as np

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


def card_document(result: dict) -> str:
    """card.md: the flag tables of both calibrations and the ablation of ``result``
    (:func:`afm_core.model.evaluate.run.run_eval`'s)."""
    return (
        "Calibration on several geometries, scored on conditions it never saw:\n\n"
        + card_markdown(result["card"])
        + "\n\nCalibration on dataset1 alone:\n\n"
        + card_markdown(result["card_dataset1_calibration"])
        + "\n\nAblation (mean over (b) and (c)):\n\n"
        + ablation_markdown(result["ablation"])
        + "\n"
    )
