"""The layout's boundaries, enforced: import-linter's contracts in pyproject.toml (the
layers; who may import zenoh, mcap, torch, foxglove and the physics; every chain of
imports, not only the direct ones), and what no import contract can say."""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("afm_core", "services", "replay")
#: lint-imports as this interpreter has it, without its cache folder in the tree
LINT = [
    sys.executable,
    "-c",
    "from importlinter.cli import lint_imports_command; lint_imports_command()",
    "--no-cache",
    "--no-logo",
]


def _lint(cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(cwd), "COLUMNS": "200"}
    return subprocess.run(LINT, cwd=cwd, env=env, capture_output=True, text=True, timeout=120)


def test_the_import_contracts_are_kept() -> None:
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 broken" in r.stdout, r.stdout


def test_a_chain_through_the_library_to_the_simulator_breaks_a_contract(tmp_path: Path) -> None:
    """The bug the direct-only check let through: the live inference path reaching the
    simulator through modules that each look innocent. On a copy of the tree, the
    predictor's transforms import the sweep, and the contracts say so, with the chain."""
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    transforms = tmp_path / "afm_core" / "model" / "transforms.py"
    transforms.write_text(transforms.read_text() + "\nfrom afm_core.sim.sweep import FORWARD\n")
    r = _lint(tmp_path)
    out = r.stdout + r.stderr
    assert r.returncode == 1, out
    assert "the live inference path never loads the simulator BROKEN" in out, out
    assert "the predictor's transforms need neither torch nor the simulator BROKEN" in out, out
    chain = [
        "services.inference -> afm_core.inference",
        "afm_core.inference -> afm_core.model.predictor",
        "afm_core.model.predictor -> afm_core.model.transforms",
        "afm_core.model.transforms -> afm_core.sim.sweep",
    ]
    assert all(link in out for link in chain), out


def _library_sources() -> list[Path]:
    return sorted((ROOT / "afm_core").rglob("*.py"))


#: what a process does and a library leaves to its caller, spelt ``module.attribute``
#: (import-linter sees ``import os``, not which of os's functions is called)
FACE = {"sys.argv", "os.system", "os.popen", "os.fork", "os.forkpty", "os.posix_spawn"}
FACE_PREFIXES = ("os.exec", "os.spawn")


def test_the_library_reads_no_argv_and_starts_no_process() -> None:
    offenders = []
    for path in _library_sources():
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
                name = f"{node.value.id}.{node.attr}"
                if name in FACE or name.startswith(FACE_PREFIXES):
                    rel = path.relative_to(ROOT).as_posix()
                    offenders.append(f"{rel}:{node.lineno} uses {name}")
    assert not offenders, "\n".join(offenders)
