"""Compiled time stepping of Eq. (1) with contact transitions located as events.

The state is x = (q1, q2, q3, q1', q2', q3') in the nondimensional units of
:mod:`afm_core.sim.params`. One drive period T = 2 pi / Omega is split into a fixed
number of classical RK4 steps. The force and the damping are smooth on each side of
the contact surface g = alpha0 but not across it, so a step never straddles it: when
the gap crosses alpha0 within a step, the crossing time is found by regula falsi on
the RK4 dense step and the step is split there, continuing on the other side with the
other regime. Every step therefore integrates a smooth vector field, and the period
map is smooth in the initial state (what Newton's method on it needs).

A contact shorter than one step that begins and ends inside it (a graze deeper than
nothing but shorter than T / steps) is not seen; at 1500 steps a period such a graze
has a depth of order 1e-6 gaps and no measurable effect.

numba is used because this loop is scalar and sequential: numpy cannot vectorise it
(measured here about 800x faster than a numpy RK4 step).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from afm_core.sim.params import SimParams

# Layout of the packed parameter vector handed to the compiled kernels.
_K, _B, _DF, _DC, _C = 0, 3, 6, 9, 12
_Y, _CV, _CD, _A0, _ON = 15, 16, 17, 18, 19
N_PARAMS = 20
STATE = 6
#: Iterations of the event search; regula falsi with the Illinois rule converges to
#: machine precision in a handful.
_EVENT_ITERS = 40


def pack(params: SimParams) -> np.ndarray:
    """The parameter vector the kernels take, float64[N_PARAMS]."""
    p = np.zeros(N_PARAMS)
    K = np.asarray(params.K, dtype=float)
    p[_K : _K + 3] = K
    p[_B : _B + 3] = params.B
    p[_DF : _DF + 3] = np.sqrt(K) / np.asarray(params.Q)
    p[_DC : _DC + 3] = np.sqrt(K) / np.asarray(params.q_contact)
    p[_C : _C + 3] = params.static
    p[_Y] = params.y
    p[_CV] = params.cv
    p[_CD] = params.cd
    p[_A0] = params.alpha_0
    p[_ON] = 1.0 if params.tip_sample else 0.0
    return p


def contact_gap(p: np.ndarray) -> float:
    """alpha0 of a packed parameter vector: the gap at which contact begins."""
    return float(p[_A0])


@nb.njit(cache=True, inline="always")
def _rhs(q1, q2, q3, v1, v2, v3, s, om2, p, contact):
    """Accelerations of the three modes at drive sine s = sin(Omega tau)."""
    y = p[_Y]
    g = 1.0 + q1 + q2 + q3 + y * s
    if p[_ON] > 0.0:
        a0 = p[_A0]
        if contact:
            d = a0 - g
            if d < 0.0:
                d = 0.0  # the contact branch extended a hair past its edge
            f = -p[_CV] / (a0 * a0) + p[_CD] * d * math.sqrt(d)
            d1, d2, d3 = p[_DC], p[_DC + 1], p[_DC + 2]
        else:
            if g < 1e-3:
                g = 1e-3  # the VdW branch extended a hair past its edge; never reached
            f = -p[_CV] / (g * g)
            d1, d2, d3 = p[_DF], p[_DF + 1], p[_DF + 2]
    else:
        f = 0.0
        d1, d2, d3 = p[_DF], p[_DF + 1], p[_DF + 2]
    drive = om2 * y * s
    a1 = f - p[_C] + p[_B] * drive - d1 * v1 - p[_K] * q1
    a2 = f - p[_C + 1] + p[_B + 1] * drive - d2 * v2 - p[_K + 1] * q2
    a3 = f - p[_C + 2] + p[_B + 2] * drive - d3 * v3 - p[_K + 2] * q3
    return a1, a2, a3


@nb.njit(cache=True, inline="always")
def _rk4(x, tau, h, omega, p, contact):
    """One classical RK4 step of length h from (x, tau) in a fixed contact regime."""
    q1, q2, q3, v1, v2, v3 = x
    om2 = omega * omega
    s0 = math.sin(omega * tau)
    sm = math.sin(omega * (tau + 0.5 * h))
    s1 = math.sin(omega * (tau + h))
    a1, a2, a3 = _rhs(q1, q2, q3, v1, v2, v3, s0, om2, p, contact)
    hh = 0.5 * h
    b1, b2, b3 = _rhs(
        q1 + hh * v1,
        q2 + hh * v2,
        q3 + hh * v3,
        v1 + hh * a1,
        v2 + hh * a2,
        v3 + hh * a3,
        sm,
        om2,
        p,
        contact,
    )
    w1, w2, w3 = v1 + hh * a1, v2 + hh * a2, v3 + hh * a3
    c1, c2, c3 = _rhs(
        q1 + hh * w1,
        q2 + hh * w2,
        q3 + hh * w3,
        v1 + hh * b1,
        v2 + hh * b2,
        v3 + hh * b3,
        sm,
        om2,
        p,
        contact,
    )
    u1, u2, u3 = v1 + hh * b1, v2 + hh * b2, v3 + hh * b3
    e1, e2, e3 = _rhs(
        q1 + h * u1,
        q2 + h * u2,
        q3 + h * u3,
        v1 + h * c1,
        v2 + h * c2,
        v3 + h * c3,
        s1,
        om2,
        p,
        contact,
    )
    z1, z2, z3 = v1 + h * c1, v2 + h * c2, v3 + h * c3
    k6 = h / 6.0
    return (
        q1 + k6 * (v1 + 2.0 * w1 + 2.0 * u1 + z1),
        q2 + k6 * (v2 + 2.0 * w2 + 2.0 * u2 + z2),
        q3 + k6 * (v3 + 2.0 * w3 + 2.0 * u3 + z3),
        v1 + k6 * (a1 + 2.0 * b1 + 2.0 * c1 + e1),
        v2 + k6 * (a2 + 2.0 * b2 + 2.0 * c2 + e2),
        v3 + k6 * (a3 + 2.0 * b3 + 2.0 * c3 + e3),
    )


@nb.njit(cache=True, inline="always")
def _gap(x, tau, omega, p):
    return 1.0 + x[0] + x[1] + x[2] + p[_Y] * math.sin(omega * tau)


@nb.njit(cache=True)
def _step(x, tau, h, omega, p, contact):
    """Advance (x, tau) by h, splitting at contact transitions.

    Returns (x_new, contact_new, events): events counts the transitions located.
    """
    if p[_ON] <= 0.0:
        return _rk4(x, tau, h, omega, p, False), False, 0
    a0 = p[_A0]
    t = tau
    rest = h
    events = 0
    for _ in range(4):  # more than four transitions inside one step never happen
        xn = _rk4(x, t, rest, omega, p, contact)
        sn = _gap(xn, t + rest, omega, p) - a0
        if (sn <= 0.0) == contact:
            return xn, contact, events
        # The regime changed inside this step: find theta with s(theta) = 0.
        lo, hi = 0.0, 1.0
        slo = _gap(x, t, omega, p) - a0
        shi = sn
        side = 0
        xt = xn
        th = 1.0
        for _it in range(_EVENT_ITERS):
            denom = shi - slo
            th = lo - slo * (hi - lo) / denom if denom != 0.0 else 0.5 * (lo + hi)
            if not (lo < th < hi):
                th = 0.5 * (lo + hi)
            xt = _rk4(x, t, th * rest, omega, p, contact)
            st = _gap(xt, t + th * rest, omega, p) - a0
            if abs(st) < 1e-14 or (hi - lo) < 1e-15:
                break
            if (st > 0.0) == (slo > 0.0):
                lo, slo = th, st
                if side == -1:
                    shi *= 0.5  # Illinois: keep the stale end from stalling the search
                side = -1
            else:
                hi, shi = th, st
                if side == 1:
                    slo *= 0.5
                side = 1
        x = xt
        t += th * rest
        rest -= th * rest
        contact = not contact
        events += 1
        if rest <= 0.0:
            return x, contact, events
    return _rk4(x, t, rest, omega, p, contact), contact, events


@nb.njit(cache=True, nogil=True)
def integrate(x0, omega, p, n_periods, steps, record_every, rec, extrema):
    """Integrate n_periods drive periods from state x0 at drive phase 0.

    x0: float64[6]. steps: RK4 steps per period. When ``rec`` has rows, the state at
    every ``record_every``-th step of the last ``rec.shape[0] * record_every / steps``
    periods is written into rec (float64[n, 6]) starting at drive phase 0.
    extrema: float64[2] receives (min gap, max gap) over the recorded periods (the last
    period when nothing is recorded), taken at every step and contact transition.
    Returns (state after the last period, transitions located).
    """
    period = 2.0 * math.pi / omega
    h = period / steps
    x = (x0[0], x0[1], x0[2], x0[3], x0[4], x0[5])
    a0 = p[_A0]
    contact = p[_ON] > 0.0 and _gap(x, 0.0, omega, p) - a0 <= 0.0
    n_rec = rec.shape[0]
    rec_periods = (n_rec * record_every) // steps
    first_rec = n_periods - rec_periods
    gmin = np.inf
    gmax = -np.inf
    events = 0
    j = 0
    for n in range(n_periods):
        recording = n >= first_rec and n_rec > 0
        tracking = recording or n == n_periods - 1
        for k in range(steps):
            tau = k * h
            if tracking:
                g = _gap(x, tau, omega, p)
                gmin = min(gmin, g)
                gmax = max(gmax, g)
            if recording and k % record_every == 0:
                for c in range(STATE):
                    rec[j, c] = x[c]
                j += 1
            x, contact, ev = _step(x, tau, h, omega, p, contact)
            events += ev
            if ev and tracking:
                gmin = min(gmin, a0)
                gmax = max(gmax, a0)
    extrema[0] = gmin
    extrema[1] = gmax
    out = np.empty(STATE)
    for c in range(STATE):
        out[c] = x[c]
    return out, events


@nb.njit(cache=True, nogil=True, parallel=True)
def integrate_batch(X0, omega, p, n_periods, steps):
    """The period map applied n_periods times to each row of X0 (float64[n, 6]), in parallel.

    Returns (final states float64[n, 6], min gap over each row's last period float64[n]).
    """
    out = np.empty_like(X0)
    gmin = np.empty(X0.shape[0])
    empty = np.empty((0, STATE))
    for i in nb.prange(X0.shape[0]):
        ext = np.empty(2)
        y, _ = integrate(X0[i], omega, p, n_periods, steps, 1, empty, ext)
        out[i] = y
        gmin[i] = ext[0]
    return out, gmin
