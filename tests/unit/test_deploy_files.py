"""docker/compose.yaml and docker/Dockerfile, and the router's bookkeeping (no network)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from afm_core import pipeline
from services import router

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker" / "compose.yaml"
#: what compose runs: the pipeline's chain and its recorder (afm_core.pipeline)
APP_SERVICES = {s.name for s in (*pipeline.CHAIN, pipeline.RECORDER)}


def compose() -> dict:
    yaml = pytest.importorskip("yaml", reason="pyyaml (the dev extra) is not installed")
    return yaml.safe_load(COMPOSE.read_text())


def _flag(cmd: list[str], *names: str) -> str | None:
    for i, a in enumerate(cmd[:-1]):
        if a in names:
            return cmd[i + 1]
    return None


def test_every_service_is_a_client_of_the_router_with_an_explicit_endpoint() -> None:
    doc = compose()
    services = doc["services"]
    assert APP_SERVICES | {"zenohd"} == set(services)
    z = services["zenohd"]
    assert z["image"].startswith("eclipse/zenoh")
    assert _flag(z["command"], "-l", "--listen") == "tcp/[::]:7447"
    assert z["restart"] in ("always", "unless-stopped")
    for name in APP_SERVICES:
        s = services[name]
        cmd = s["command"]
        assert isinstance(cmd, list), name  # exec form: SIGTERM reaches the service
        assert _flag(cmd, "-m", "--mode") == "client", name
        assert _flag(cmd, "-e", "--connect") == "tcp/zenohd:7447", name
        assert s["restart"] in ("always", "unless-stopped", "on-failure"), name
        assert "zenohd" in s["depends_on"], name
        assert s["build"]["dockerfile"] == "docker/Dockerfile", name
    rec = services["recorder"]
    out = _flag(rec["command"], "--out")
    assert any(v.split(":")[1] == out for v in rec["volumes"])
    assert out and rec["volumes"][0].split(":")[0] in doc["volumes"]


def test_compose_runs_each_stage_with_its_own_command() -> None:
    """Each compose service is a stage of the pipeline, run by that stage's afm command."""
    from services.cli import SERVICES

    for name in APP_SERVICES:
        stage = pipeline.BY_NAME[name]
        command = compose()["services"][name]["command"][0]
        assert command == stage.command and SERVICES[command][0] == stage.module, name


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose not installed")
def test_docker_compose_accepts_the_file() -> None:
    r = subprocess.run(
        ["docker-compose", "-f", str(COMPOSE), "config", "-q"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr


def test_dockerfile_installs_the_project_and_runs_afm() -> None:
    text = (ROOT / "docker" / "Dockerfile").read_text()
    assert text.count("FROM ") == 1 and "FROM python:3.11-slim" in text
    assert "pip install ." in text
    assert 'ENTRYPOINT ["afm"]' in text


def test_session_watch_counts_arrivals_and_departures() -> None:
    w = router.SessionWatch()
    joined, left = w.update({"a": "client", "b": "client", "c": "peer"})
    assert set(joined) == {"a", "b", "c"} and not left
    assert w.gauges() == {"clients": 2.0, "peers": 1.0, "routers": 0.0, "sessions": 3.0}
    joined, left = w.update({"a": "client", "d": "router"})
    assert joined == {"d": "router"} and left == {"b": "client", "c": "peer"}
    assert w.counters == {"sessions_joined": 4, "sessions_left": 2}
    assert w.gauges()["sessions"] == 2.0


def test_router_refuses_a_bad_instrument(capsys) -> None:
    assert router.cli(["-i", "no/slash"]) == 2
    assert "router: error" in capsys.readouterr().err


SECURE = ROOT / "docker" / "compose.secure.yaml"


def test_secure_override_puts_every_service_on_tls_with_only_its_own_files(tmp_path) -> None:
    """docker/compose.secure.yaml: zenohd on TLS with the router config; each service a TLS
    client as the instrument user, mounting the CA and its own file and no key, and every
    path a config file names is one the override mounts."""
    import json

    from afm_core.security import init_secure_dir

    yaml = pytest.importorskip("yaml", reason="pyyaml (the dev extra) is not installed")
    over = yaml.safe_load(SECURE.read_text())["services"]
    assert set(over) == APP_SERVICES | {"zenohd"}
    z = over["zenohd"]
    assert _flag(z["command"], "-l", "--listen") == "tls/[::]:7447"
    assert _flag(z["command"], "-c", "--config") == "/secure/router.json5"
    sd = init_secure_dir(tmp_path / "secure", hosts=("zenohd",), seen_at="/secure")

    def mounted(service: dict) -> dict[str, str]:  # container path -> host file name
        out = {}
        for v in service["volumes"]:
            host, inside, *_ = v.split(":")
            if host.startswith("./secure/"):
                out[inside] = host.removeprefix("./secure/")
        return out

    router_files = mounted(z)
    assert router_files["/secure/router.json5"] == "router.json5"
    tls = json.loads(sd.router_config.read_text())["transport"]
    named = [*tls["link"]["tls"].values(), tls["auth"]["usrpwd"]["dictionary_file"]]
    assert set(named) <= set(router_files), named
    inst = json.loads(sd.client_config("instrument").read_text())["transport"]["link"]["tls"]
    for name in APP_SERVICES:
        cmd = over[name]["command"]
        assert _flag(cmd, "-m", "--mode") == "client", name
        assert _flag(cmd, "-e", "--connect") == "tls/zenohd:7447", name
        assert _flag(cmd, "-c", "--config") == "/secure/instrument.json5", name
        files = mounted(over[name])
        assert set(files.values()) == {"ca.pem", "instrument.json5"}, (name, files)
        assert inst["root_ca_certificate"] in files, name
    for f in router_files.values():  # what the override mounts exists in a made folder
        assert (sd.path / f).is_file(), f


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose not installed")
def test_docker_compose_accepts_the_secure_override() -> None:
    r = subprocess.run(
        ["docker-compose", "-f", str(COMPOSE), "-f", str(SECURE), "config", "-q"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
