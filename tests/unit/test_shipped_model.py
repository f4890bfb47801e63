"""The default model shipped inside the package: loadable alone, small, calibrated, and
its flags right on a fresh simulated sweep."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from afm_core.model import flags as fl
from afm_core.model.evaluate import steady_windows
from afm_core.model.predictor import Predictor
from afm_core.model.shipped import DEFAULT_MODEL, default_points
from afm_core.sim.params import preset
from afm_core.sim.sweep import run_sweep, sweep_omegas
from afm_core.sim.truth import default_rule


@pytest.fixture(scope="module")
def pred() -> Predictor:
    return Predictor.load()


def test_shipped_artifact_is_small_and_loads_with_torch_alone() -> None:
    size = DEFAULT_MODEL.stat().st_size + DEFAULT_MODEL.with_suffix(".json").stat().st_size
    assert size < 5e6
    code = (
        "import sys, torch; m = torch.jit.load(sys.argv[1]); "
        "x = torch.zeros(1, m.points, m.input_size); y, c, s = m(x, None); "
        "print(m.points, tuple(y.shape))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(DEFAULT_MODEL)], capture_output=True, text=True, check=True
    )
    n = default_points()
    assert out.stdout.split()[0] == str(n)


def test_manifest_carries_calibrated_flags_and_its_card(pred) -> None:
    m = pred.manifest
    fset = fl.FlagSet.from_dict(m["flags"])
    assert set(fset.probes) == {2, 3}
    assert all(set(p) == set(fl.SOURCES) for p in fset.probes.values())
    assert set(fset.default_source.values()) <= {"qrnn", "harmonic"}
    assert fset.rule == default_rule().describe()  # calibrated on the truth everything uses
    assert m["points_per_period"] == default_points()
    pred.check_stream(default_points(), ["u_nm", "udot_nm_per_s"])


def test_flags_follow_mode_two_across_a_fresh_sweep(pred) -> None:
    """dataset1, y = 0.0063, forward: mode 2's amplification grows along the tapping
    branch toward the 6:1 resonance that ends it (active from Omega 1.018 to 1.054)."""
    r = run_sweep(preset("dataset1"), sweep_omegas(0.99, 1.055, 0.005), "forward", pred.points)
    active = default_rule().active_steps(r)[:, 0]
    assert not active[0] and active[-1]
    x = steady_windows(r)
    feats = fl.window_features(x, pred(x).cells)
    fset = fl.FlagSet.from_dict(pred.manifest["flags"])
    flags = fset.flags(fset.probabilities(feats))
    for src in ("harmonic", fset.default_source[2]):
        f = flags[2][src]
        # off before the branch, on at its end; the probes calibrated across the
        # population switch on about three steps (0.015 in Omega) before the resonance
        # rule on dataset1 (in-family mode-2 F1 0.66-0.69 in the card): 11 of 14 agree
        assert not f[0] and f[-1], (src, f, active)
        assert np.mean(f == active) >= 0.75, (src, f, active)
