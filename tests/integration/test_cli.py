"""Every entry point, run as a subprocess the way a person runs it."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time

import numpy as np
import pytest


def afm(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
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
    assert summary["forward"]["tapping"]  # one span or more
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


RANDOM = bytes(range(256)) * 16  # 4 KiB that are no file format's


def _tree(root) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["inspect", "missing.mcap"], "missing.mcap: no such file"),
        (["inspect", "folder"], "folder is a folder, not an MCAP recording"),
        (["eval", "--model", "garbage.ts", "-o", "out"], "garbage.ts: not a TorchScript model"),
        (["eval", "garbage.ts", "-o", "out"], "garbage.ts: not a TorchScript model"),
        (["eval", "--model", "missing.ts", "-o", "out"], "missing.ts: no such file"),
        (["eval", "--sweep", "garbage.npz", "-o", "out"], "garbage.npz: not a sweep"),
        (["up", "--preset", "bogus", "--duration", "1"], "--preset"),
        (["up", "--record-raw", "sometimes", "--duration", "1"], "every:N"),
        (["up", "--record", "rec", "--record-raw", "sometimes", "--duration", "1"], "every:N"),
        (["analyze", "missing.mcap"], "missing.mcap: no such file"),
        (["analyze", "folder"], "folder is a folder"),
        (["analyze", "garbage.mcap"], "garbage.mcap: not an MCAP file"),
        (["report", "missing.mcap", "-o", "out"], "missing.mcap: no such file"),
        (["report", "folder", "-o", "out"], "folder is a folder"),
        (["report", "garbage.mcap", "-o", "out"], "garbage.mcap: not an MCAP file"),
        (["replay", "missing.mcap"], "missing.mcap: no such file"),
        (["mcap", "recover", "missing.mcap"], "missing.mcap: no such file"),
        (["sim", "sweep", "--set", "Q=abc", "--out", "s.npz", "-q"], "Q: Input should be"),
        (["sim", "sweep", "--direction", "sideways"], "invalid choice: 'sideways'"),
        (["up", "--bogus", "--duration", "1"], "unrecognized arguments: --bogus"),
    ],
    ids=lambda x: " ".join(x) if isinstance(x, list) else None,
)
def test_everyday_mistakes_are_one_line_exit_2_nothing_created(tmp_path, argv, fragment) -> None:
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "run.mcap").write_bytes(RANDOM)
    for name in ("garbage.ts", "garbage.npz", "garbage.mcap"):
        (tmp_path / name).write_bytes(RANDOM)
    before = _tree(tmp_path)
    t = time.monotonic()
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", *argv],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    seconds = time.monotonic() - t
    lines = out.stderr.splitlines()
    assert out.returncode == 2, out.stderr
    assert len(lines) == 1 and lines[0].startswith(f"afm {argv[0]}"), out.stderr
    assert ": error: " in lines[0] and fragment in lines[0], lines[0]
    assert _tree(tmp_path) == before  # no output folder or file made before the failure
    assert seconds < 30  # it fails before the work (about 1 s; torch's import: 3 s)


def test_sim_sweep_prints_rounded_floats(tmp_path) -> None:
    """No float's binary tail (1.0554999999999999): 7 significant digits at most."""
    out = afm(
        "sim",
        "sweep",
        "--start",
        "1.05",
        "--stop",
        "1.056",
        "--step",
        "0.0005",
        "--direction",
        "forward",
        "--points",
        "100",
        "--out",
        str(tmp_path / "s.npz"),
        "-q",
    )
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["steps"] == 13
    for number in re.findall(r"\d+\.\d+(?:e-?\d+)?", out.stdout):
        digits = number.split("e")[0].replace(".", "").lstrip("0")
        assert len(digits) <= 7, number
