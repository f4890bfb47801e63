"""What the simulator knows and an experiment does not: which modes are active.

Two rules turn a sweep into "mode 2 active" / "mode 3 active" at every step, and every
evaluation writes the rule it used next to its numbers (``describe()``):

- ``"resonance"`` (:class:`ResonanceRule`, the physical one): a mode is active when the
  internal resonance amplifies it, i.e. its response at harmonics >= 2 of the drive is
  many times its quasi-static response to the same tip-force harmonics. The tip force
  appears on both sides, so the score does not scale with the drive or the indentation.
- ``"ratio"`` (:class:`ModeRule`, the old one, kept for comparison): RMS(q_i) / RMS(q1)
  above a fixed cut, which rises smoothly with the amplitude on the tapping branch.

docs/truth.md shows both along the eval sweeps and gives the measured numbers.
"""

from __future__ import annotations

from typing import Annotated, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from afm_core.sim.params import SimParams
from afm_core.sim.sweep import BACKWARD, FORWARD, SweepResult


class TruthRule(Protocol):
    """What every truth rule offers (both of this module's rules are frozen pydantic models)."""

    def score(self, r: SweepResult) -> np.ndarray: ...
    def thresholds(self) -> np.ndarray: ...
    def active_steps(self, r: SweepResult) -> np.ndarray: ...
    def describe(self) -> str: ...


class ModeRule(BaseModel):
    """Mode i is active when RMS(q_i) / RMS(q1) >= its threshold (RMS about the mean).

    The old rule (``"ratio"``): about half of each mode's peak ratio on dataset 1.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode2_ratio: Annotated[float, Field(description="Threshold on RMS(q2)/RMS(q1)", gt=0)] = 1e-2
    mode3_ratio: Annotated[float, Field(description="Threshold on RMS(q3)/RMS(q1)", gt=0)] = 2e-3

    def active(self, rms_q: np.ndarray) -> np.ndarray:
        """bool[S, 2]: modes 2 and 3 active, from rms_q float[S, 3]."""
        rms_q = np.asarray(rms_q)
        r = rms_q[:, 1:] / rms_q[:, :1]
        return r >= self.thresholds()

    def score(self, r: SweepResult) -> np.ndarray:
        """float[S, 2]: RMS(q2)/RMS(q1) and RMS(q3)/RMS(q1), what the thresholds cut."""
        return r.rms_q[:, 1:] / r.rms_q[:, :1]

    def thresholds(self) -> np.ndarray:
        """float[2]: the cuts on :meth:`score` for modes 2 and 3."""
        return np.array([self.mode2_ratio, self.mode3_ratio])

    def active_steps(self, r: SweepResult) -> np.ndarray:
        """bool[S, 2]: modes 2 and 3 active at every step of sweep ``r`` (the interface
        every truth rule has: a rule may read a step's neighbours along the sweep)."""
        return self.active(r.rms_q)

    def describe(self) -> str:
        return (
            f"mode 2 active: RMS(q2)/RMS(q1) >= {self.mode2_ratio:g}; "
            f"mode 3 active: RMS(q3)/RMS(q1) >= {self.mode3_ratio:g}"
        )


def tip_force(params: SimParams, g: np.ndarray) -> np.ndarray:
    """F_ts(g) elementwise (units k1 eta*, positive repulsive): SimParams.force on arrays."""
    g = np.asarray(g, dtype=float)
    if not params.tip_sample:
        return np.zeros_like(g)
    a0 = params.alpha_0
    vdw = -params.cv / np.maximum(g, a0) ** 2
    contact = -params.cv / a0**2 + params.cd * np.maximum(a0 - g, 0.0) ** 1.5
    return np.where(g > a0, vdw, contact)


def orbit_force(r: SweepResult) -> np.ndarray:
    """float[S, N]: the tip force F_ts(g(tau)) over each step's sampled period.

    Sample j lies at drive phase 2 pi j / N, so the gap is g = 1 + u + y sin(2 pi j / N).
    """
    n = r.points_per_period
    g = 1.0 + r.u + r.y * np.sin(2 * np.pi * np.arange(n) / n)
    return tip_force(r.params, g)


def harmonics(x: np.ndarray, n_max: int) -> np.ndarray:
    """complex[..., H]: the Fourier coefficients of harmonics 2..n_max of signals that
    are periodic over their last axis (one drive period); H = n_max - 1, fewer when the
    sampling resolves fewer (the Nyquist harmonic is left out)."""
    n = x.shape[-1]
    top = min(n_max, (n - 1) // 2)
    return np.fft.rfft(x, axis=-1)[..., 2 : top + 1] / n


class ResonanceRule(BaseModel):
    """Mode i (2 or 3) is active when the internal resonance amplifies it.

    Its score at a step is the modal amplification

        A_i = RMS over n = 2..n_max of q_i's harmonic n
              / (RMS over n = 2..n_max of F_ts(g(tau))'s harmonic n / K_i),

    the mode's response at the harmonics of the drive over its quasi-static response to
    the same tip-force harmonics. Away from any n:1 resonance a mode follows the force
    (A ~ 1-1.5); at the 6:1 (mode 2) or 17:1 (mode 3) internal resonance the n-th
    harmonic is amplified and A reaches 20-30. The drive enters only through the force,
    which both sides share, so A does not grow with the drive or the indentation.

    A step counts as active when A_i >= the mode's gain threshold, the tip force has
    harmonics to amplify (their RMS >= ``force_floor``: free air and non-contact steps
    have ~1e-7-1e-4 and score 0), and the mode's largest harmonic is its resonant one,
    round(sqrt(K_i) / Omega). Per step: no neighbours are needed. Period-k and
    unresolved steps are scored on the one period the sweep keeps (an approximation).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode2_gain: Annotated[
        float, Field(description="Threshold on mode 2's amplification A_2 (6:1)", gt=1)
    ] = 5.0
    mode3_gain: Annotated[
        float, Field(description="Threshold on mode 3's amplification A_3 (17:1)", gt=1)
    ] = 5.0
    force_floor: Annotated[
        float,
        Field(
            description="RMS of the tip force's harmonics 2..n_max (units k1 eta*) below "
            "which a step has nothing to amplify: score 0, inactive",
            gt=0,
        ),
    ] = 1e-3
    max_harmonic: Annotated[
        int, Field(description="Highest drive harmonic n_max counted (17:1 needs > 17)", ge=20)
    ] = 40

    def thresholds(self) -> np.ndarray:
        """float[2]: the cuts on :meth:`score` for modes 2 and 3."""
        return np.array([self.mode2_gain, self.mode3_gain])

    def analyse(self, r: SweepResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(score float[S, 2], dominant harmonic int[S, 2], resonant harmonic int[S, 2])
        of modes 2 and 3 at every step of ``r``."""
        K = np.asarray(r.params.K)
        fh = harmonics(orbit_force(r), self.max_harmonic)  # [S, H]
        qh = harmonics(r.q[:, 1:], self.max_harmonic)  # [S, 2, H]
        f_rms = np.sqrt(np.sum(np.abs(fh) ** 2, axis=-1))  # [S]
        q_rms = np.sqrt(np.sum(np.abs(qh) ** 2, axis=-1))  # [S, 2]
        forced = f_rms >= self.force_floor
        # q_rms / (f_rms / K_i), with no division where the force has no harmonics
        gain = q_rms * K[1:] / np.where(forced, f_rms, 1.0)[:, None]
        score = np.where(forced[:, None], gain, 0.0)
        dominant = 2 + np.argmax(np.abs(qh), axis=-1)
        resonant = np.rint(np.sqrt(K[None, 1:]) / r.omega[:, None]).astype(int)
        return score, dominant, resonant

    def score(self, r: SweepResult) -> np.ndarray:
        """float[S, 2]: the amplifications A_2, A_3 (0 where the force has no harmonics)."""
        return self.analyse(r)[0]

    def active_steps(self, r: SweepResult) -> np.ndarray:
        """bool[S, 2]: modes 2 and 3 active at every step of sweep ``r``."""
        score, dominant, resonant = self.analyse(r)
        return (score >= self.thresholds()) & (dominant == resonant)

    def describe(self) -> str:
        return (
            "mode i active: its response at drive harmonics 2.."
            f"{self.max_harmonic} >= gain x its quasi-static response to the same "
            f"tip-force harmonics (gain {self.mode2_gain:g} for mode 2, "
            f"{self.mode3_gain:g} for mode 3), its largest harmonic the resonant "
            f"round(sqrt(K_i)/Omega), force harmonics RMS >= {self.force_floor:g}"
        )


#: The truth rules by name: "ratio" (the old RMS-ratio cut) and "resonance" (physical).
RULES: dict[str, type[ModeRule] | type[ResonanceRule]] = {
    "ratio": ModeRule,
    "resonance": ResonanceRule,
}


#: the rule the emulator's truth, training labels and afm eval use unless told otherwise
DEFAULT_RULE = "resonance"


def default_rule() -> ModeRule | ResonanceRule:
    """The truth rule everything uses unless told otherwise (:data:`DEFAULT_RULE`)."""
    return rule(DEFAULT_RULE)


def rule(name: str, **settings) -> ModeRule | ResonanceRule:
    """The truth rule called ``name`` (see :data:`RULES`), its thresholds from ``settings``."""
    try:
        cls = RULES[name]
    except KeyError:
        raise ValueError(f"unknown truth rule {name!r}; choose one of {sorted(RULES)}") from None
    return cls(**settings)


def _spans(omega: np.ndarray, mask: np.ndarray) -> list[list[float]]:
    """The runs of consecutive steps where ``mask`` holds, each [lowest, highest] Omega,
    in sweep order: two disjoint regions are two spans, never one that joins them."""
    out = []
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(np.int8), [0]))))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        w = omega[a:b]
        out.append([float(w.min()), float(w.max())])
    return out


def sweep_summary(r: SweepResult, rule: TruthRule | None = None) -> dict:
    """Branches, hysteresis and peak modal ratios of a sweep, as plain numbers (Omega);
    the active spans by ``rule`` (default: :func:`default_rule`)."""
    rule = rule or default_rule()
    out: dict = {"steps": r.n_steps, "y": r.y, "rule": rule.describe()}
    contact = r.min_gap <= r.alpha0
    active = rule.active_steps(r)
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
