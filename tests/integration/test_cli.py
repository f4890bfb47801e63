"""Every entry point, run as a subprocess the way a person runs it."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np


def afm(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "afm_core.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd,
    )


def test_help_lists_the_subcommands() -> None:
    out = afm("--help")
    assert out.returncode == 0
    for name in ("sim", "bench"):
        assert name in out.stdout
    assert "sweep" in afm("sim", "--help").stdout
    assert "--set" in afm("sim", "sweep", "--help").stdout


def test_sim_sweep_writes_npz_and_plot(tmp_path) -> None:
    out = afm(
        "sim",
        "sweep",
        "--start",
        "0.99",
        "--stop",
        "1.06",
        "--step",
        "0.01",
        "--points",
        "100",
        "--out",
        str(tmp_path / "s.npz"),
        "--plot",
        str(tmp_path / "s.png"),
        "--quiet",
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["steps"] == 16
    assert summary["forward"]["tapping"] is not None
    with np.load(tmp_path / "s.npz") as data:
        assert data["q"].shape == (16, 3, 100)
        assert data["u"].shape == (16, 100)
        assert set(np.unique(data["direction"])) == {-1, 1}
    assert (tmp_path / "s.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sim_sweep_in_khz(tmp_path) -> None:
    out = afm(
        "sim",
        "sweep",
        "--khz",
        "--start",
        "165",
        "--stop",
        "167",
        "--step",
        "1",
        "--direction",
        "forward",
        "--points",
        "50",
        "--out",
        str(tmp_path / "k.npz"),
        "-q",
    )
    assert out.returncode == 0, out.stderr
    with np.load(tmp_path / "k.npz") as data:
        np.testing.assert_allclose(data["drive_frequency_hz"], [165e3, 166e3, 167e3])


def test_bad_input_is_a_clear_error_not_a_traceback(tmp_path) -> None:
    for args, message in (
        (["--set", "nope=1"], "unknown parameter"),
        (["--step", "-0.1"], "step must be positive"),
        (["--config", str(tmp_path / "none.toml")], "config file not found"),
    ):
        out = afm("sim", "sweep", "--out", str(tmp_path / "x.npz"), "-q", *args)
        assert out.returncode == 2
        assert message in out.stderr
        assert "Traceback" not in out.stderr


def test_bench_sim_prints_json() -> None:
    out = afm("bench", "sim", "--steps", "6", "--points", "300", "-q")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["seconds"] > 0 and result["baseline"]["seconds"] > 0
    assert result["baseline"]["max_abs_u_difference"] < 1e-4


def test_bench_model_prints_json_with_its_matmul_baseline() -> None:
    out = afm("bench", "model", "--quick")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["matmul_gflops"] > 0
    impls = {r["impl"] for r in result["results"]}
    assert len(impls) == 3 and all(r["windows_per_s"] > 0 for r in result["results"])
