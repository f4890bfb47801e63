"""compare: offline flags against the recorded live ones, and against the recorded truth.

- :func:`truth_scores`: flag F1 and AUC of every source against the truth's mode2_active
  and mode3_active (a window belongs to the truth step whose samples hold its start
  sample);
- :func:`compare_live`: the live ``modes`` and ``alerts`` compared window by window with
  the analysed ones (same run and period index): flags (booleans) exactly, probabilities
  within :data:`PROBABILITY_TOLERANCE`. Inference is deterministic, but only per batch
  composition: the same window in a batch of another size gets cell states that differ
  at the 1e-7 level (the matmul's blocking), which moved the QRNN sources' probabilities
  by up to 1.4e-6 on a recorded sweep (harmonic and ptp, which read the signal only, not
  at all). So ``afm analyze`` analyses a recording with live modes in the live batches by
  default (each ends where a live Modes message ended): the probabilities then equal the
  live ones bit for bit.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import numpy as np

from afm_core import messages as m
from afm_core.model import flags as fl
from replay.offline import Analysis, Flags

#: probabilities of the same window from batches of other sizes agree to this
PROBABILITY_TOLERANCE = 1e-5


def _alert_key(x: m.Alert) -> tuple:
    return (x.run_id, x.mode, x.transition, x.cause, x.period_index, x.confirmed_period_index)


def compare_live(analysed: Flags, live: Flags, alerts: list, live_alerts: list) -> dict:
    """Window by window (same run and period): flags equal, probabilities within
    :data:`PROBABILITY_TOLERANCE`; debounced alerts equal."""
    mine = analysed.index()
    both = [(i, mine[k]) for k, i in live.index().items() if k in mine]
    # another model may have other sources: the ones both have are compared
    sources = {
        mode: sorted(set(live.active[mode]) & set(analysed.active[mode])) for mode in fl.MODES
    }
    equal, worst = 0, 0.0
    for i, j in both:
        same = True
        for mode in fl.MODES:
            for s in sources[mode]:
                same &= live.active[mode][s][i] == analysed.active[mode][s][j]
                worst = max(
                    worst, abs(live.probability[mode][s][i] - analysed.probability[mode][s][j])
                )
        equal += same
    debounced = [_alert_key(x) for x in live_alerts if x.cause == "debounced"]
    mine_alerts = [_alert_key(x) for x in alerts if x.cause == "debounced"]
    return {
        "model": live.model,
        "windows": len(live),
        "windows_compared": len(both),
        "windows_only_live": len(live) - len(both),
        "sources_compared": sources,
        "flags_equal": equal,
        "probability_max_abs_diff": worst,
        "probability_tolerance": PROBABILITY_TOLERANCE,
        "probabilities_within_tolerance": worst <= PROBABILITY_TOLERANCE,
        "alerts": len(live_alerts),
        "alerts_debounced": len(debounced),
        "alerts_equal": debounced == mine_alerts,
    }


def truth_scores(a: Analysis) -> dict | None:
    """F1/AUC of every source against the truth step each window's start sample lies in;
    again over the settled windows alone (a window that starts within the step's
    ``transient_samples`` rings from the previous orbit, which the step's truth, of its
    steady orbit, does not describe yet)."""
    if not a.truth:
        return None
    by_run: dict[str, list[m.Truth]] = defaultdict(list)
    for t in a.truth:
        by_run[t.run_id].append(t)
    starts = {r: np.array([t.first_sample for t in ts]) for r, ts in by_run.items()}
    label = {2: [], 3: []}
    rows = []
    settled: list[bool] = []
    f = a.flags
    for i, (r, p) in enumerate(zip(f.run_id, f.period_index, strict=True)):
        s = a.start_sample.get((r, p))
        if s is None or r not in by_run:
            continue
        k = int(np.searchsorted(starts[r], s, side="right")) - 1
        if k < 0:
            continue
        t = by_run[r][k]
        if s >= t.first_sample + t.n_samples:
            continue
        rows.append(i)
        settled.append(s >= t.first_sample + t.transient_samples)
        label[2].append(t.mode2_active)
        label[3].append(t.mode3_active)
    calm = np.array(settled, bool)
    out: dict[str, Any] = {
        "windows_labelled": len(rows),
        "windows_ringing": int((~calm).sum()),
        "rule": a.truth[0].rule,
    }
    idx = np.array(rows, int)
    for name, keep in (("", np.ones(len(rows), bool)), ("settled_", calm)):
        for mode in fl.MODES:
            y = np.array(label[mode], bool)[keep]
            sel = idx[keep]
            out[f"{name}mode{mode}"] = {
                s: fl.scores(
                    np.asarray(f.probability[mode][s])[sel],
                    np.asarray(f.active[mode][s])[sel],
                    y,
                )
                for s in sorted(f.probability[mode])
            }
    return out
