"""The checks of what a user gives a command, and the numbers a command prints."""

from __future__ import annotations

import pytest
from pydantic import BaseModel, Field

from afm_core.config import UserError, describe, input_file, output_file, output_folder
from afm_core.tidy import tidy


def test_input_file_says_what_is_wrong(tmp_path) -> None:
    with pytest.raises(UserError, match="no such file; give the path of an MCAP recording"):
        input_file(tmp_path / "none.mcap", "an MCAP recording", ".mcap")
    with pytest.raises(UserError, match=r"is a folder, not an MCAP recording$"):
        input_file(tmp_path, "an MCAP recording", ".mcap")
    (tmp_path / "a.mcap").write_bytes(b"")
    with pytest.raises(UserError, match=r"name the file in it: .*a\.mcap"):
        input_file(tmp_path, "an MCAP recording", ".mcap")
    (tmp_path / "b.mcap").write_bytes(b"")
    with pytest.raises(UserError, match=r"one of its 2 \.mcap files"):
        input_file(tmp_path, "an MCAP recording", ".mcap")
    assert input_file(tmp_path / "a.mcap", "an MCAP recording") == tmp_path / "a.mcap"


def test_outputs_are_checked_before_the_work(tmp_path) -> None:
    (tmp_path / "file").write_text("")
    with pytest.raises(UserError, match="is a file; give a folder"):
        output_folder(tmp_path / "file")
    assert output_folder(tmp_path / "new") == tmp_path / "new"
    with pytest.raises(UserError, match=r"--json .* is a folder"):
        output_file(tmp_path, "--json")
    with pytest.raises(UserError, match="no folder"):
        output_file(tmp_path / "nowhere" / "r.json", "--json")
    assert not (tmp_path / "new").exists() and not (tmp_path / "nowhere").exists()


def test_a_pydantic_error_is_one_line() -> None:
    class M(BaseModel):
        q: tuple[float, float]
        n: int = Field(ge=1)

    with pytest.raises(ValueError) as info:
        M(q="abc", n=0)
    text = describe(info.value)
    assert "\n" not in text
    assert text.startswith("q: Input should be a valid tuple (got 'abc'); n: ")


def test_tidy_keeps_seven_significant_digits() -> None:
    got = tidy({"omega": 1.0554999999999999, "r": [0.049972315912820975, 3, True], "s": "x"})
    assert got == {"omega": 1.0555, "r": [0.04997232, 3, True], "s": "x"}
    assert tidy(166000.0) == 166000.0 and tidy(1.5e-7) == 1.5e-7
