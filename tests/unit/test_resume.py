"""A consumer's run position, kept on this host for the process that replaces it."""

from __future__ import annotations

from afm_core.streams import Position
from services._resume import ResumeFile, state_dir


def test_a_position_saved_is_the_one_loaded_and_garbage_is_ignored(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("AFM_STATE_DIR", str(tmp_path / "state"))
    assert state_dir() == tmp_path / "state"
    f = ResumeFile("sim0", "featurizer", every_s=3600)
    assert f.load() is None  # nothing yet
    p = Position(run_id="r1", seq=41, next_sample=41 * 65536)
    f.save(lambda: p)
    assert ResumeFile("sim0", "featurizer").load() == p
    f.save(lambda: p.model_copy(update={"seq": 42}))  # within every_s: not written
    assert ResumeFile("sim0", "featurizer").load() == p
    f.save(lambda: p.model_copy(update={"seq": 43}), force=True)  # a stop writes at once
    assert ResumeFile("sim0", "featurizer").load().seq == 43
    assert (tmp_path / "state").stat().st_mode & 0o777 == 0o700
    f.path.write_text('{"run_id": "r1", "seq": -5}')
    assert ResumeFile("sim0", "featurizer").load() is None
    f.path.write_bytes(b"\x00garbage")
    assert ResumeFile("sim0", "featurizer").load() is None
    assert ResumeFile("sim0", "inference").load() is None  # one file a service
