"""Settings written once: flags, help, a settings file and the environment, from the
service's pydantic model (services/_settings.py), lowest to highest in that order."""

from __future__ import annotations

import argparse
from typing import Annotated, Literal

import pytest
from pydantic import BaseModel, ConfigDict, Field

from afm_core.config import ConfigError
from services._settings import add_settings, settings_of


class Inner(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    windows: Annotated[int, Field(description="Windows that agree", ge=1)] = 3
    level: float | None = None


class Demo(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    thin: Annotated[int, Field(description="One window every thin periods (100 %)", ge=1)] = 100
    names: Annotated[list[str], Field(description="Keys")] = ["**"]
    kind: Annotated[Literal["a", "b"], Field(description="Which")] = "a"
    views: Annotated[bool, Field(description="Write views")] = True
    table: dict[str, int] = {}
    inner: Inner = Inner()


def parse(argv: list[str], env: dict[str, str] | None = None, **kw) -> Demo:
    p = argparse.ArgumentParser()
    add_settings(p, Demo, "demo", flags={"names": "--keys"}, **kw)
    return settings_of(p.parse_args(argv), Demo, "demo", env=env or {}, **kw)


def test_every_field_is_a_flag_with_its_description_and_default() -> None:
    p = argparse.ArgumentParser()
    add_settings(p, Demo, "demo", flags={"names": "--keys"})
    text = p.format_help()
    for flag in ("--thin", "--keys", "--kind {a,b}", "--views, --no-views", "--inner-windows"):
        assert flag in text, flag
    assert "One window every thin periods (100 %) (default: 100)" in " ".join(text.split())
    assert "--table" not in text  # a dict: the file only
    assert parse([]) == Demo()


def test_flags_then_environment_then_file_then_defaults(tmp_path) -> None:
    f = tmp_path / "s.toml"
    f.write_text('[demo]\nthin = 7\nkind = "b"\n[demo.inner]\nwindows = 9\n[other]\nx = 1\n')
    env = {"AFM_DEMO_THIN": "8", "AFM_DEMO_INNER__LEVEL": "0.5"}
    got = parse(["--settings", str(f), "--keys", "raw", "periods", "--no-views"], env)
    assert got == Demo(
        thin=8, kind="b", names=["raw", "periods"], views=False, inner=Inner(windows=9, level=0.5)
    )
    assert parse(["--settings", str(f), "--thin", "3"], env).thin == 3
    assert parse([], {"AFM_SETTINGS": str(f)}).thin == 7
    assert parse([], defaults={"thin": 42}).thin == 42  # a service's own default


@pytest.mark.parametrize(
    ("argv", "env", "fragment"),
    [
        (["--thin", "0"], {}, "thin: Input should be greater than or equal to 1 (got 0)"),
        ([], {"AFM_DEMO_THINN": "3"}, "AFM_DEMO_THINN: no demo setting of that name"),
        ([], {"AFM_DEMO_THIN": "many"}, "thin: Input should be a valid integer"),
    ],
)
def test_a_bad_value_is_one_line_naming_the_field(argv, env, fragment) -> None:
    with pytest.raises(ConfigError) as exc:
        parse(argv, env)
    assert fragment in str(exc.value) and "\n" not in str(exc.value)


def test_a_file_key_no_field_takes_is_refused(tmp_path) -> None:
    f = tmp_path / "s.toml"
    f.write_text("[demo]\nthinn = 3\n")
    with pytest.raises(ConfigError, match=r"s.toml \[demo\].*thinn: Extra inputs"):
        parse(["--settings", str(f)])


def test_the_environment_is_read_as_each_field_reads(tmp_path) -> None:
    class Paths(BaseModel):
        model_config = ConfigDict(extra="forbid")
        out: str = "recordings"
        names: list[str] = ["**"]
        orders: list[int] = [1, 2]

    def env_parse(env: dict[str, str]) -> Paths:
        p = argparse.ArgumentParser()
        add_settings(p, Paths, "p")
        return settings_of(p.parse_args([]), Paths, "p", env=env)

    got = env_parse({"AFM_P_OUT": "2024", "AFM_P_NAMES": "raw", "AFM_P_ORDERS": "3,6"})
    assert (got.out, got.names, got.orders) == ("2024", ["raw"], [3, 6])
    assert env_parse({"AFM_P_OUT": "a,b", "AFM_P_NAMES": '["x", "y"]'}).out == "a,b"


def test_a_value_where_a_table_belongs_and_what_own_flags_set_are_refused(tmp_path) -> None:
    f = tmp_path / "s.toml"
    f.write_text("[demo]\ninner = 5\n")
    with pytest.raises(ConfigError, match="inner is a table of settings, not a value"):
        parse(["--settings", str(f), "--inner-windows", "3"])
    g = tmp_path / "t.toml"
    g.write_text("[demo]\nthin = 5\n")
    p = argparse.ArgumentParser()
    add_settings(p, Demo, "demo", exclude=("thin",))
    args = p.parse_args(["--settings", str(g)])
    with pytest.raises(ConfigError, match="thin is set by this service's own flags"):
        settings_of(args, Demo, "demo", env={}, overrides={"thin": 7})
    with pytest.raises(ConfigError, match="AFM_DEMO_THIN: no demo setting"):
        settings_of(
            p.parse_args([]), Demo, "demo", env={"AFM_DEMO_THIN": "3"}, overrides={"thin": 7}
        )
    assert settings_of(p.parse_args([]), Demo, "demo", env={}, overrides={"thin": 7}).thin == 7
