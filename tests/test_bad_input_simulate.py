"""simulate refuses outputs larger than the free disk or memory before any work; help texts
show each default once."""

import re

import pytest

from lfmloc.cli import build_parser, main
from lfmloc.forward import dataset as sim_cli


def test_a_recording_larger_than_the_disk_is_refused_before_anything_is_made(tmp_path, capsys):
    out = tmp_path / "huge"
    assert (
        main(
            [
                "simulate",
                "--out",
                str(out),
                "--sensor-px",
                "256",
                "--frames",
                "100000000",
                "--quiet",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert "free" in err and "TB" in err and "\n" not in err
    assert not out.exists()


def test_memory_is_checked_too(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sim_cli, "_available_memory_bytes", lambda: 10_000_000)
    out = tmp_path / "m"
    assert (
        main(["simulate", "--out", str(out), "--sensor-px", "256", "--frames", "20", "--quiet"])
        == 2
    )
    assert "memory" in capsys.readouterr().err
    assert not out.exists()


def test_needs_grow_with_frames_sources_and_pixel_depth():
    a = sim_cli.simulation_needs(10, 5, (64, 64), noise=True, spike_rate_hz=1.0)
    b = sim_cli.simulation_needs(20, 5, (64, 64), noise=True, spike_rate_hz=1.0)
    c = sim_cli.simulation_needs(10, 5, (64, 64), noise=False, spike_rate_hz=1.0)
    d = sim_cli.simulation_needs(10, 50, (64, 64), noise=True, spike_rate_hz=1.0)
    assert b.disk_bytes > a.disk_bytes and b.memory_bytes > a.memory_bytes
    assert c.disk_bytes - a.disk_bytes == 10 * 64 * 64 * 2  # float32 frames are twice uint16
    assert d.memory_bytes > a.memory_bytes
    assert a.disk_bytes >= 10 * 64 * 64 * 2


def _help(command: str) -> str:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return sub.choices[command].format_help()


@pytest.mark.parametrize("command", ["demo", "simulate", "render", "views", "evaluate"])
def test_help_shows_each_default_at_most_once(command, monkeypatch):
    monkeypatch.setenv("COLUMNS", "300")
    text = _help(command)
    options = re.split(r"\n  (?=-)", text.split("options:", 1)[1])
    for opt in options:
        flat = " ".join(opt.split())
        assert flat.count("(default:") <= 1, flat
    if command in ("demo", "simulate"):
        flat = " ".join(text.split())
        assert "--scattering, --no-scattering" in flat
