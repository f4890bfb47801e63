"""The layout's boundaries, enforced: who may import zenoh, mcap, torch and the physics."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

# module prefix -> the only files (relative to ROOT) allowed to import it
ALLOWED = {
    "zenoh": {"afm_core/transport.py"},
    "mcap": {"replay/mcap_io.py"},
    "torch": {"afm_core/model", "services/inference.py", "replay/analyze.py"},
    "foxglove": {"services/foxglove.py"},
}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def _sources() -> list[Path]:
    return [p for pkg in ("afm_core", "services", "replay") for p in (ROOT / pkg).rglob("*.py")]


def test_boundary_imports_stay_in_their_modules() -> None:
    offenders = []
    for path in _sources():
        rel = path.relative_to(ROOT).as_posix()
        for name in _imports(path):
            top = name.split(".")[0]
            if top in ALLOWED and not any(rel.startswith(a) for a in ALLOWED[top]):
                offenders.append(f"{rel} imports {name}")
    assert not offenders, "\n".join(offenders)


#: what a service other than fpga_sim may take from the simulator: the parameters'
#: vocabulary (pydantic only; afm up checks --preset against it before starting anything)
PARAMETERS = "afm_core.sim.params"


def test_only_the_simulator_service_imports_the_physics() -> None:
    offenders = [
        p.relative_to(ROOT).as_posix()
        for p in (ROOT / "services").rglob("*.py")
        if p.name != "fpga_sim.py"
        and any(n.startswith("afm_core.sim") and n != PARAMETERS for n in _imports(p))
    ]
    assert not offenders
