"""Parameters: presets, TOML files and --set overrides, with clear errors."""

from __future__ import annotations

import argparse

import pytest

from afm_core.config import ConfigError, layered
from afm_core.sim.params import SimParams, preset


def test_presets_are_the_papers() -> None:
    d1, d2 = preset("dataset1"), preset("dataset2")
    assert d1.K == (1.0, 39.739, 294.0) and d2.K == (1.0, 37.739, 300.0)
    assert d1.y_values == (0.0024, 0.0026, 0.0031, 0.0041, 0.0063)
    assert d2.y_values == (0.0023, 0.0025, 0.003, 0.004, 0.0062)
    assert d1.y == 0.0063 and d2.y == 0.0062


def test_force_constants_from_physical_quantities() -> None:
    p = preset("dataset1")
    assert p.cv == pytest.approx(1.667e-5, rel=1e-3)
    assert p.cd == pytest.approx(7.33, rel=1e-3)
    assert p.alpha_0 == pytest.approx(0.03)
    # the force is continuous at contact onset, and C balances the rest state
    assert p.force(p.alpha_0) == pytest.approx(p.force(p.alpha_0 + 1e-12), rel=1e-6)
    assert p.static == (p.force(1.0),) * 3


def test_set_overrides_whole_and_indexed_values() -> None:
    p = layered(SimParams, preset("dataset1"), sets=["K2=37.7", "Q=100,200,300", "y=0.004"])
    assert p.K == (1.0, 37.7, 294.0)
    assert p.Q == (100.0, 200.0, 300.0)
    assert p.y == 0.004 and p.preset == "dataset1"
    assert layered(SimParams, preset("dataset1"), sets=["tip_sample=false"]).tip_sample is False


def test_toml_file_then_set(tmp_path) -> None:
    f = tmp_path / "p.toml"
    f.write_text("[sim]\ny = 0.0031\nmodulus_gpa = 1.1\nK = [1.0, 38.0, 290.0]\n")
    p = layered(SimParams, preset("dataset1"), config=f, sets=["y=0.0041"], table="sim")
    assert p.modulus_gpa == 1.1 and p.K == (1.0, 38.0, 290.0) and p.y == 0.0041


@pytest.mark.parametrize(
    ("sets", "message"),
    [
        (["nope=1"], "unknown parameter 'nope'"),
        (["y"], "name=value"),
        (["K4=1"], "only 3 elements"),
        (["Q=1,-2,3"], "Q must be positive"),
        (["y=-1"], "greater than or equal"),
        (["a0_nm=20"], "below the rest gap"),
    ],
)
def test_bad_overrides_say_why(sets, message) -> None:
    with pytest.raises(ConfigError, match=message):
        layered(SimParams, preset("dataset1"), sets=sets)


def test_missing_or_broken_toml(tmp_path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        layered(SimParams, config=tmp_path / "absent.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("y = = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        layered(SimParams, config=bad)


def test_shared_memory_flag_reaches_the_zenoh_config() -> None:
    """--shm-mib: 0 turns Zenoh's shared memory off; N sizes its pool."""
    import json

    from afm_core.transport import TransportConfig, zenoh_config
    from services._runner import add_transport_args, transport_config

    p = argparse.ArgumentParser()
    add_transport_args(p)
    off = zenoh_config(transport_config(p.parse_args(["--shm-mib", "0"])))
    assert json.loads(off.get_json("transport/shared_memory/enabled")) is False
    on = zenoh_config(transport_config(p.parse_args(["--shm-mib", "64"])))
    assert json.loads(on.get_json("transport/shared_memory/enabled")) is True
    pool = on.get_json("transport/shared_memory/transport_optimization/pool_size")
    assert json.loads(pool) == 64 << 20
    assert transport_config(p.parse_args([])).shm_pool_mib == TransportConfig().shm_pool_mib
