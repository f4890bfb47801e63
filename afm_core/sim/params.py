"""Parameters of the three-mode tapping-mode cantilever model (Eq. (1) of the paper).

Everything the simulator needs is one pydantic model, :class:`SimParams`. The
equation is nondimensional: lengths in units of the equilibrium gap eta* (``gap_nm``),
time tau = omega0 * t with omega0 = 2 pi f0.

    q_i'' + D_i(g) q_i' + K_i q_i = F_ts(g) - C_i + B_i Omega^2 y sin(Omega tau),  i = 1..3
    z = q1 + q2 + q3 + y sin(Omega tau),   g = 1 + z   (g = 0: tip touches the sample plane)

    F_ts(g) = -c_v / g^2                              for g >  alpha0  (van der Waals)
    F_ts(g) = -c_v / alpha0^2 + c_d (alpha0 - g)^1.5  for g <= alpha0  (DMT contact)
    D_i     = sqrt(K_i) / Q_i         out of contact,  sqrt(K_i) / Q_contact_i in contact

``C_i`` is the static term: by default C_i = F_ts(1), so that the undriven cantilever
rests at q = 0 with the gap at its nominal value. The force constants come from the
physical quantities (Hamaker constant, tip radius, effective modulus, k1, gap) unless
given directly.
"""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, model_validator

Triple = tuple[float, float, float]

#: Base-excitation participation factors (4/L) * integral(psi_i) of a clamped-free beam
#: with tip-normalised modes.
BASE_EXCITATION: Triple = (1.566, -0.868, 0.509)


class SimParams(BaseModel):
    """Every parameter of Eq. (1), with the physical scaling that gives nm and seconds."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    preset: Annotated[str, Field(description="Name of the preset these values started from")] = (
        "custom"
    )
    K: Annotated[Triple, Field(description="Modal stiffness K_i, normalised by k1")] = (
        1.0,
        39.739,
        294.0,
    )
    B: Annotated[Triple, Field(description="Base-excitation participation factor B_i")] = (
        BASE_EXCITATION
    )
    Q: Annotated[Triple, Field(description="Quality factor Q_i out of contact")] = (
        300.0,
        600.0,
        900.0,
    )
    Q_contact: Annotated[
        Triple | None,
        Field(description="Quality factor Q_i in contact; default Q_i / contact_damping_factor"),
    ] = None
    contact_damping_factor: Annotated[
        float, Field(description="Damping in contact relative to out of contact", gt=0)
    ] = 3.0
    C: Annotated[
        Triple | None,
        Field(description="Static term C_i; default F_ts(1) for every mode (rest at q = 0)"),
    ] = None
    y: Annotated[float, Field(description="Dither (base) amplitude, in gaps", ge=0)] = 0.0063
    y_values: Annotated[
        tuple[float, ...], Field(description="Drive amplitudes of this preset's sweeps (paper)")
    ] = ()
    tip_sample: Annotated[
        bool, Field(description="Tip-sample force on; false is free air (linear limit)")
    ] = True

    # Physical quantities the force constants come from.
    f0_hz: Annotated[float, Field(description="First free resonance f0, Hz", gt=0)] = 166e3
    k1_n_per_m: Annotated[float, Field(description="Mode-1 stiffness k1, N/m", gt=0)] = 20.0
    gap_nm: Annotated[float, Field(description="Equilibrium gap eta*, nm (unit length)", gt=0)] = (
        10.0
    )
    tip_radius_nm: Annotated[float, Field(description="Tip radius R, nm", gt=0)] = 10.0
    hamaker_j: Annotated[float, Field(description="Hamaker constant H, J", ge=0)] = 2e-19
    a0_nm: Annotated[float, Field(description="Intermolecular distance a0, nm", gt=0)] = 0.3
    modulus_gpa: Annotated[float, Field(description="Effective modulus E*, GPa", ge=0)] = 11.0

    # Direct force constants (nondimensional); None = computed from the quantities above.
    c_v: Annotated[float | None, Field(description="VdW constant H R / (6 k1 eta*^3)")] = None
    c_d: Annotated[float | None, Field(description="DMT constant (4/3) E* sqrt(R eta*) / k1")] = (
        None
    )
    alpha0: Annotated[float | None, Field(description="Contact onset gap a0 / eta*")] = None

    # Integration.
    steps_per_period: Annotated[
        int, Field(description="Minimum RK4 steps per drive period", ge=100)
    ] = 1500

    @model_validator(mode="after")
    def _check(self) -> SimParams:
        if any(k <= 0 for k in self.K):
            raise ValueError(f"K must be positive, got {self.K}")
        if any(q <= 0 for q in self.Q):
            raise ValueError(f"Q must be positive, got {self.Q}")
        if self.Q_contact is not None and any(q <= 0 for q in self.Q_contact):
            raise ValueError(f"Q_contact must be positive, got {self.Q_contact}")
        if self.alpha_0 >= 1:
            raise ValueError(f"alpha0 = {self.alpha_0} must be below the rest gap 1")
        return self

    # Derived quantities -------------------------------------------------------------
    @property
    def cv(self) -> float:
        if self.c_v is not None:
            return self.c_v
        r, eta = self.tip_radius_nm * 1e-9, self.gap_nm * 1e-9
        return self.hamaker_j * r / (6 * self.k1_n_per_m * eta**3)

    @property
    def cd(self) -> float:
        if self.c_d is not None:
            return self.c_d
        r, eta = self.tip_radius_nm * 1e-9, self.gap_nm * 1e-9
        return (4 / 3) * self.modulus_gpa * 1e9 * math.sqrt(r * eta) / self.k1_n_per_m

    @property
    def alpha_0(self) -> float:
        return self.alpha0 if self.alpha0 is not None else self.a0_nm / self.gap_nm

    @property
    def q_contact(self) -> Triple:
        if self.Q_contact is not None:
            return self.Q_contact
        f = self.contact_damping_factor
        return (self.Q[0] / f, self.Q[1] / f, self.Q[2] / f)

    def force(self, g: float) -> float:
        """F_ts(g), nondimensional (units k1 eta*), positive repulsive."""
        if not self.tip_sample:
            return 0.0
        a0 = self.alpha_0
        if g > a0:
            return -self.cv / g**2
        return -self.cv / a0**2 + self.cd * (a0 - g) ** 1.5

    @property
    def static(self) -> Triple:
        if self.C is not None:
            return self.C
        f1 = self.force(1.0)
        return (f1, f1, f1)

    @property
    def omega0_rad_s(self) -> float:
        return 2 * math.pi * self.f0_hz

    @property
    def nm_per_unit(self) -> float:
        return self.gap_nm


def _preset(name: str, K: Triple, y_values: tuple[float, ...]) -> SimParams:
    return SimParams(preset=name, K=K, y=max(y_values), y_values=y_values)


#: The paper's two synthetic data sets (Fig. 2): 6:1 and 17:1 internal resonances,
#: well separated (dataset1) and almost colliding (dataset2).
PRESETS: dict[str, SimParams] = {
    "dataset1": _preset("dataset1", (1.0, 39.739, 294.0), (0.0024, 0.0026, 0.0031, 0.0041, 0.0063)),
    "dataset2": _preset("dataset2", (1.0, 37.739, 300.0), (0.0023, 0.0025, 0.003, 0.004, 0.0062)),
}


def preset(name: str) -> SimParams:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
