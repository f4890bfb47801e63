"""The model card, from the scores: the ``summary`` block of eval.json (the held-out
family at one noise level with the shipped probes, the dynamics, the disjointness check)
with its targets met or not, each mode's default alert source, and card.md, their
markdown. (Not ``card.py``: the package re-exports the function :func:`card`.)"""

from __future__ import annotations

import math

CARD_SOURCES = ("qrnn", "untrained", "harmonic", "logistic", "qrnn_mean", "qrnn_unit", "ptp")
SUMMARY_SOURCES = ("qrnn", "untrained", "harmonic", "logistic")
#: the shippable sources an alert may come from (the live node computes them)
ALERT_SOURCES = ("qrnn", "harmonic")


def better_source(f1s: dict[str, float]) -> str:
    """The source with the higher held-out F1; the matched filter on a tie (the network
    has to win to be trusted)."""
    return max(f1s, key=lambda s: (f1s[s], s == "harmonic"))


def default_sources(flags: dict, condition: str = "heldout") -> dict:
    """Per mode the alert source (qrnn or harmonic) with the higher F1 on ``condition``."""
    return {
        mode: better_source({s: flags[condition][mode][s]["f1"] for s in ALERT_SOURCES})
        for mode in ("2", "3")
    }


def _num(x):
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x


def summary(result: dict, heldout: str) -> dict:
    """eval.json's ``summary``: the held-out family with the shipped probes."""
    flags = result["flags"]["heldout"]
    out: dict = {"heldout": heldout, "noise_percent": result["noise_percent"]}
    for mode in ("2", "3"):
        block = {}
        for s in SUMMARY_SOURCES:
            block[f"{s}_f1"] = _num(flags[mode][s]["f1"])
            block[f"{s}_f1_ci"] = flags[mode][s]["f1_ci"]
            block[f"{s}_auc"] = _num(flags[mode][s]["auc"])
        block["positives"] = flags[mode]["qrnn"]["positives"]
        block["steps"] = flags[mode]["qrnn"]["n"]
        block["qrnn_minus"] = flags[mode].get("qrnn_minus", {})
        out[f"mode{mode}"] = block
    fc = result["dynamics"]["forecast"]
    out["forecast_skill_transient"] = fc.get("after_steps", {}).get("skill")
    out["forecast_skill_jumps"] = fc.get("after_jumps", {}).get("skill")
    lat = result["dynamics"]["onset_latency"].get("pooled", {})
    out["onset_latency_periods"] = {s: lat.get(s, {}).get("median") for s in SUMMARY_SOURCES}
    out["onset_events"] = result["dynamics"]["onset_latency"].get("events", 0)
    d = result["disjoint"]
    # no shared step, and no scored orbit within the tolerance of a calibration orbit
    out["grids_disjoint"] = bool(d.get("scored_disjoint", d["disjoint"]))
    out["orbits_left_out_near_calibration"] = d.get("excluded_from_flag_scores", 0)
    out["targets"] = targets(out)
    return out


def targets(s: dict) -> dict:
    """Each target of issue 12, met or not, with the numbers."""

    def f(v):
        return float("nan") if v is None else v

    def g(v) -> str:
        return "none" if v is None else f"{v:.3g}"

    m2, m3 = s["mode2"], s["mode3"]
    lat = s["onset_latency_periods"]
    lq, lh = (math.inf if lat[k] is None else lat[k] for k in ("qrnn", "harmonic"))
    skill = s["forecast_skill_transient"]
    rows = {
        "mode3_qrnn_beats_untrained_by_0.05": (
            f(m3["qrnn_f1"]) >= f(m3["untrained_f1"]) + 0.05,
            f"{g(m3['qrnn_f1'])} vs {g(m3['untrained_f1'])} + 0.05",
        ),
        "mode2_qrnn_within_0.02_of_harmonic": (
            f(m2["qrnn_f1"]) >= f(m2["harmonic_f1"]) - 0.02,
            f"{g(m2['qrnn_f1'])} vs {g(m2['harmonic_f1'])} - 0.02",
        ),
        "mode3_qrnn_within_0.02_of_harmonic": (
            f(m3["qrnn_f1"]) >= f(m3["harmonic_f1"]) - 0.02,
            f"{g(m3['qrnn_f1'])} vs {g(m3['harmonic_f1'])} - 0.02",
        ),
        "forecast_skill_transient_above_0.3": (
            skill is not None and skill > 0.3,
            g(skill),
        ),
        "qrnn_onset_latency_at_most_harmonic": (
            lq <= lh and math.isfinite(lq),
            f"{g(lat['qrnn'])} vs {g(lat['harmonic'])} periods",
        ),
    }
    return {k: {"met": bool(v[0]), "measured": v[1]} for k, v in rows.items()}


def _g(v) -> str:
    return "none" if v is None else f"{v:.3g}"


def _ci(d: dict) -> str:
    lo, hi = d["f1_ci"]
    return f"{d['f1']:.2f} [{lo:.2f}, {hi:.2f}] ({d['auc']:.2f})"


def card_markdown(flags: dict, descriptions: dict[str, str]) -> str:
    """Per condition and mode every source's F1 [95 % CI] (AUC)."""
    head = " | ".join(CARD_SOURCES)
    lines = [
        f"| condition | mode | positives / steps | {head} |",
        "|---|---|---|" + "---|" * len(CARD_SOURCES),
    ]
    for cond, modes in flags.items():
        for mode, srcs in modes.items():
            q = srcs["qrnn"]
            cells = " | ".join(_ci(srcs[s]) if s in srcs else "-" for s in CARD_SOURCES)
            where = descriptions.get(cond, cond)
            lines.append(f"| {where} | {mode} | {q['positives']} / {q['n']} | {cells} |")
    return "\n".join(lines)


def card(result: dict) -> dict:
    """The card the manifest carries: the summary, the tables' numbers and the rule."""
    return {
        "rule": result["rule"],
        "summary": result["summary"],
        "flags": result["flags"],
        "calibration": result["calibration"],
        "default_sources": result["default_sources"],
    }


def card_document(result: dict) -> str:
    """card.md: the summary and its targets, every condition's flag table, the dynamics."""
    s = result["summary"]
    lines = [
        f"Rule: {result['rule']}",
        "",
        f"Calibration: {result['calibration']['population']} "
        f"({result['calibration']['windows']} windows, leave-one-geometry-out); "
        f"k = {result['k_periods']}; scores at {result['noise_percent']:g} % noise with the "
        "shipped probes (one set, never refitted per condition).",
        "",
        f"Held-out family: {s['heldout']}",
        "",
        "Targets:",
        "",
    ]
    for k, v in s["targets"].items():
        lines.append(f"- {k}: {'met' if v['met'] else 'NOT met'} ({v['measured']})")
    lines += [
        "",
        "Mode flags, F1 [95 % bootstrap CI over steps] (AUC):",
        "",
        card_markdown(result["flags"], result["conditions"]),
        "",
        "Forecast skill (1 - MSE/MSE persistence, first periods after steps): "
        f"{_g(s['forecast_skill_transient'])}; after jumps: {_g(s['forecast_skill_jumps'])}",
        "",
        f"Onset latency (median periods from the step to the confirmed flag, "
        f"{s['onset_events']} onsets; none: most never confirmed): "
        + ", ".join(f"{k} {_g(v)}" for k, v in s["onset_latency_periods"].items()),
        "",
        f"Calibration and evaluation disjoint: {s['grids_disjoint']}",
        "",
    ]
    return "\n".join(lines)
