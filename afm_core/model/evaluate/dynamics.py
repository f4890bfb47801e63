"""Where dynamics matter, on sweeps with transients (the first K periods after every
frequency step): how many periods after a step that switches a mode on its flag is
confirmed, and the forecast's skill against persistence over the first periods after
each step (and after jumps).

Onset latency: at every step where the truth switches a mode on (the step before it, in
the same direction, had it off), the motion after the step is integrated from the
previous step's orbit for :data:`ONSET_PERIODS` periods (as the live emulator plays it:
a mode builds up over hundreds of periods, which the sweep's recorded transient periods
are too few to show), each period with its own noise, read one window at a time as the
live inference node reads them (each window alone, the model's state fresh), and
debounced as it debounces (``DebounceConfig().windows`` consecutive windows at p >= the
probe's threshold; the debouncer starts inactive at the step). Latency = periods from
the step to the confirming window, inclusive (the debounce itself costs that many); a
flag never confirmed within those periods is a miss (latency infinite: the median is
then null when most are misses). The same debounce for every source.

Forecast skill = 1 - MSE(model) / MSE(persistence) of u over the next period, against
the noise-free truth, pooled over the first ``periods`` transient periods of every step;
persistence = "the next period is a copy of this (noisy) one". Jumps: steps whose
steady amplitude differs from the previous step's (same direction) by more than 20 %.
"""

from __future__ import annotations

import numpy as np

from afm_core.inference import DebounceConfig
from afm_core.model import flags as fl
from afm_core.model.data import channels, featurizer_noise
from afm_core.model.evaluate.conditions import ONE_GAP_RMS_NM
from afm_core.model.evaluate.scoring import features
from afm_core.model.predictor import Predictor
from afm_core.sim.sweep import SweepResult
from afm_core.sim.transients import ring_states

JUMP = 0.2
#: periods read after an onset step: the motion integrated from the previous orbit for
#: this long (a mode an internal resonance pumps up takes hundreds of periods: Q3 / pi =
#: 290 periods is one decay time of mode 3 at Q3 = 900; the live emulator plays it so)
ONSET_PERIODS = 600


def onsets(r: SweepResult, rule) -> list[tuple[int, int]]:
    """(step, mode index) where the truth switches a mode on along the sweep."""
    a = rule.active_steps(r)
    same = np.r_[False, r.direction[1:] == r.direction[:-1]]
    out = []
    for i in range(a.shape[1]):
        on = np.flatnonzero(a[:, i] & np.r_[False, ~a[:-1, i]] & same)
        out += [(int(s), i) for s in on]
    return out


def jumps(r: SweepResult, threshold: float = JUMP) -> np.ndarray:
    """bool (S,): steps whose amplitude changed by more than ``threshold`` (relative)."""
    same = np.r_[False, r.direction[1:] == r.direction[:-1]]
    prev = np.r_[r.amplitude[:1], r.amplitude[:-1]]
    return same & (np.abs(r.amplitude - prev) > threshold * prev)


def confirmed_at(prob: np.ndarray, threshold: float, windows: int) -> np.ndarray:
    """Per row of prob (E, T): the index of the window that confirms the flag
    (``windows`` consecutive at p >= threshold), -1 if none."""
    on = prob >= threshold
    run = np.zeros(prob.shape[0], int)
    out = np.full(prob.shape[0], -1)
    for t in range(prob.shape[1]):
        run = np.where(on[:, t], run + 1, 0)
        hit = (run >= windows) & (out < 0)
        out[hit] = t
    return out


def onset_latency(
    pred: Predictor,
    twin: Predictor | None,
    fset: fl.FlagSet,
    sweeps: dict[str, SweepResult],
    rule,
    noise_percent: float,
    rng: np.random.Generator,
    periods: int = ONSET_PERIODS,
    sources: tuple[str, ...] = ("qrnn", "untrained", "harmonic", "logistic"),
) -> dict:
    """Onset latency (periods) of every source's debounced flag, per mode and pooled."""
    debounce = DebounceConfig().windows
    noise_nm = noise_percent / 100 * ONE_GAP_RMS_NM
    modes: list[int] = []
    per_event: list[dict] = []  # each event's probabilities, mode -> source -> (T,)
    for r in sweeps.values():
        p = r.params
        for s, i in onsets(r, rule):
            q, qdot = ring_states(r, s, periods)
            x = channels(q, qdot, p.gap_nm, p.omega0_rad_s)[:, None]  # (T, 1, N, 2)
            x = x + featurizer_noise(x.shape[:-1], noise_nm, rng)
            per_event.append(fset.probabilities(features(pred, twin, x)))
            modes.append(i)
    if not per_event:
        return {"events": 0}
    E, T = len(per_event), periods
    probs = {
        mode: {src: np.stack([e[mode][src] for e in per_event]) for src in per_event[0][mode]}
        for mode in fl.MODES
    }
    modes = np.asarray(modes)
    out: dict = {
        "events": int(E),
        "periods_read": int(T),
        "debounce_windows": debounce,
        "by_mode": {},
    }
    pooled: dict[str, np.ndarray] = {}
    for i, mode in enumerate(fl.MODES):
        sel = modes == i
        out["by_mode"][str(mode)] = {"events": int(sel.sum())}
        for src in sources:
            if src not in probs[mode]:
                continue
            p = probs[mode][src][sel]
            at = confirmed_at(p, fset.probes[mode][src].threshold, debounce)
            lat = np.where(at >= 0, at + 1, np.inf).astype(float)
            pooled[src] = np.concatenate([pooled.get(src, np.zeros(0)), lat])
            out["by_mode"][str(mode)][src] = _latency_stats(lat)
    out["pooled"] = {s: _latency_stats(v) for s, v in pooled.items()}
    return out


def _latency_stats(lat: np.ndarray) -> dict:
    if lat.size == 0:
        return {"median": None, "detected": 0, "missed": 0}
    med = float(np.median(lat))
    hit = lat[np.isfinite(lat)]
    return {
        "median": med if np.isfinite(med) else None,
        "mean_detected": float(hit.mean()) if hit.size else None,
        "detected": int(hit.size),
        "missed": int(lat.size - hit.size),
    }


def forecast_skill(
    pred: Predictor,
    sweeps: dict[str, SweepResult],
    noise_percent: float,
    rng: np.random.Generator,
    periods: int = 5,
) -> dict:
    """1 - MSE/MSE_persistence of the next period after each of the first ``periods``
    transient periods of every step, pooled over ``sweeps``; also on jumps alone."""
    noise_nm = noise_percent / 100 * ONE_GAP_RMS_NM
    xs, ys, jump = [], [], []
    for r in sweeps.values():
        K = r.transient_q.shape[1]
        if K < 2:
            continue
        p = r.params
        trans = channels(r.transient_q, r.transient_qdot, p.gap_nm, p.omega0_rad_s)
        j = min(periods, K - 1)
        xs.append(trans[:, :j].reshape(-1, *trans.shape[2:]))
        ys.append(trans[:, 1 : j + 1].reshape(-1, *trans.shape[2:]))
        jump.append(np.repeat(jumps(r), j))
    if not xs:
        return {}
    x, y, jump = np.concatenate(xs), np.concatenate(ys), np.concatenate(jump)
    xn = x + featurizer_noise(x.shape[:-1], noise_nm, rng)
    model = np.concatenate([pred.next_period(xn[i : i + 512], 1) for i in range(0, len(xn), 512)])
    err_m = np.mean((model[..., 0] - y[..., 0]) ** 2, axis=1)
    err_p = np.mean((xn[..., 0] - y[..., 0]) ** 2, axis=1)
    out = {"periods": periods, "windows": len(x), "jump_windows": int(jump.sum())}
    for name, sel in (("after_steps", np.ones_like(jump)), ("after_jumps", jump)):
        if sel.any():
            m, q = float(err_m[sel].mean()), float(err_p[sel].mean())
            out[name] = {"mse_nm2": m, "persistence_mse_nm2": q, "skill": 1 - m / q}
    return out
