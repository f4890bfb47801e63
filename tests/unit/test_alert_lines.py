"""afm alerts for a person: one short line an alert; JSON stays what programs read."""

from __future__ import annotations

from afm_core import messages as m
from services.alerts import alert_line, build_parser


def _alert(**over) -> m.Alert:
    fields = dict(
        instrument="sim0",
        run_id="20261215T120000-abc123",
        seq=3,
        t_ns=1_765_800_000_123_000_000,
        mode=2,
        transition="onset",
        cause="debounced",
        drive_frequency_hz=166_320.5,
        period_index=123_456,
        confirmed_period_index=123_756,
        window_t_ns=1,
        probability=0.934,
        probabilities={"harmonic": 0.934},
        source="harmonic",
        debounce_windows=3,
        threshold_on={"harmonic": 0.5},
        threshold_off={"harmonic": 0.45},
        rule="rms ratio",
    )
    return m.Alert.make(**{**fields, **over})


def test_an_alert_is_one_short_line_a_person_reads() -> None:
    line = alert_line(_alert())
    assert "mode 2 ON  at 166.321 kHz  p 0.93 by harmonic, 3 windows" in line, line
    assert line.endswith("3 windows  run 20261215T120000-abc123")
    assert len(line) <= 100 and "\n" not in line and "{" not in line
    gone = alert_line(_alert(transition="clear", cause="run_change", probability=0.0))
    assert "mode 2 off at 166.321 kHz (run change)  run 2026" in gone, gone


def test_json_when_asked_or_piped_text_when_asked() -> None:
    p = build_parser()
    assert p.parse_args([]).as_json is None  # decided by whether stdout is a terminal
    assert p.parse_args(["--json"]).as_json is True
    assert p.parse_args(["--text"]).as_json is False
