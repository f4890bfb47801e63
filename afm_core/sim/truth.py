"""What the simulator knows and an experiment does not: which modes are active.

The rule that turns modal RMS ratios into "mode 2 active" / "mode 3 active" is a
stated, configurable choice (about half of each mode's peak ratio on dataset 1), and
every evaluation writes the rule it used next to its numbers.
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from afm_core.sim.sweep import BACKWARD, FORWARD, SweepResult


class ModeRule(BaseModel):
    """Mode i is active when RMS(q_i) / RMS(q1) >= its threshold (RMS about the mean)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode2_ratio: Annotated[float, Field(description="Threshold on RMS(q2)/RMS(q1)", gt=0)] = 1e-2
    mode3_ratio: Annotated[float, Field(description="Threshold on RMS(q3)/RMS(q1)", gt=0)] = 2e-3

    def active(self, rms_q: np.ndarray) -> np.ndarray:
        """bool[S, 2]: modes 2 and 3 active, from rms_q float[S, 3]."""
        rms_q = np.asarray(rms_q)
        r = rms_q[:, 1:] / rms_q[:, :1]
        return r >= np.array([self.mode2_ratio, self.mode3_ratio])

    def active_steps(self, r: SweepResult) -> np.ndarray:
        """bool[S, 2]: modes 2 and 3 active at every step of sweep ``r`` (the interface
        every truth rule has: a rule may read a step's neighbours along the sweep)."""
        return self.active(r.rms_q)

    def describe(self) -> str:
        return (
            f"mode 2 active: RMS(q2)/RMS(q1) >= {self.mode2_ratio:g}; "
            f"mode 3 active: RMS(q3)/RMS(q1) >= {self.mode3_ratio:g}"
        )


def _spans(omega: np.ndarray, mask: np.ndarray) -> list[list[float]]:
    """The runs of consecutive steps where ``mask`` holds, each [lowest, highest] Omega,
    in sweep order: two disjoint regions are two spans, never one that joins them."""
    out = []
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(np.int8), [0]))))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        w = omega[a:b]
        out.append([float(w.min()), float(w.max())])
    return out


def sweep_summary(r: SweepResult, rule: ModeRule | None = None) -> dict:
    """Branches, hysteresis and peak modal ratios of a sweep, as plain numbers (Omega)."""
    rule = rule or ModeRule()
    out: dict = {"steps": r.n_steps, "y": r.y, "rule": rule.describe()}
    contact = r.min_gap <= r.alpha0
    active = rule.active(r.rms_q)
    for d, name in ((FORWARD, "forward"), (BACKWARD, "backward")):
        sel = r.direction == d
        if not sel.any():
            continue
        w = r.omega[sel]
        info: dict = {"tapping": _spans(w, contact[sel])}
        for mode in (2, 3):
            ratio = r.ratio(mode)[sel]
            i = int(np.argmax(ratio))
            info[f"peak_ratio_q{mode}"] = float(ratio[i])
            info[f"peak_ratio_q{mode}_omega"] = float(w[i])
            info[f"mode{mode}_active"] = _spans(w, active[sel, mode - 2])
        info["unresolved_steps"] = int(np.sum(r.period[sel] == 0))
        info["period_k_steps"] = int(np.sum(r.period[sel] > 1))
        out[name] = info
    fwd, bwd = r.direction == FORWARD, r.direction == BACKWARD
    if fwd.any() and bwd.any():
        wf, wb = r.omega[fwd], r.omega[bwd][::-1]
        if wf.shape == wb.shape and np.allclose(wf, wb):
            af, ab = r.amplitude[fwd], r.amplitude[bwd][::-1]
            differ = np.abs(af - ab) > 0.05 * max(af.max(), ab.max())
            out["hysteresis"] = _spans(wf, differ)
    return out
