"""`risnoma room rates | map` from the shell."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from risnoma.deploy import cli

pytestmark = pytest.mark.xdist_group("processes")  # starts processes: all such tests share one worker

RISNOMA = [sys.executable, "-m", "risnoma.deploy.cli"]
EXAMPLE = ["--positions", "1.05,5.45;4.05,5.45;6.95,5.45", "--phases", "0,2,4,6", "--powers", "3,2,0"]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*RISNOMA, "room", *args], capture_output=True, text=True, timeout=120)


def test_rates_json_is_the_worked_example():
    out = _run("rates", *EXAMPLE, "--json")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert set(data) == {"gains", "rates", "order", "sum_rate"}
    assert data["order"] == [1, 2, 0]
    assert data["sum_rate"] == pytest.approx(0.4356, rel=1e-4)
    fixed = json.loads(_run("rates", *EXAMPLE, "--order", "0,1,2", "--json").stdout)
    assert fixed["sum_rate"] == pytest.approx(0.0258, rel=1e-3)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--positions", "1.5,2.0;4.05,5.45;6.95,5.45", "--phases", "0,2,4,6", "--powers", "3,2,0"],
            "inside an obstacle",
        ),
        (["--positions", "9,1;4.05,5.45;6.95,5.45", "--phases", "0,2,4,6", "--powers", "3,2,0"], "outside the room"),
        (["--positions", "1,1;2", "--phases", "0,2,4,6", "--powers", "3,2,0"], "--positions"),
        ([*EXAMPLE[:4], "--powers", "3,2,9"], "power levels"),
        ([*EXAMPLE, "--scheme", "NOPE"], "scheme"),
        ([*EXAMPLE, "--elements", "22"], "elements"),
    ],
)
def test_rates_clear_errors(args, message, capsys):
    assert cli.main(["room", "rates", *args]) == 2
    assert message in capsys.readouterr().err


def test_rates_table(capsys):
    assert cli.main(["room", "rates", *EXAMPLE]) == 0
    assert "sum-rate 0.4356" in capsys.readouterr().out


def test_map_writes_a_png(tmp_path):
    assert cli.main(["room", "map", "--out", str(tmp_path / "room.png")]) == 0
    assert (tmp_path / "room.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


ROOM_TOML = '[room]\nelements = 30\nscheme = "RIS-OMA"\nphase_bits = 2\n'


@pytest.mark.parametrize(
    ("flags", "phases", "title"),
    [
        ([], "0,1,2,3,0,1", "RIS-OMA, K = 30, B0 = 2"),  # the file, untouched by flag defaults
        (["--scheme", "RIS-NOMA"], "0,1,2,3,0,1", "RIS-NOMA, K = 30, B0 = 2"),
        (["--phase-bits", "3"], "0,1,2,7,0,1", "RIS-OMA, K = 30, B0 = 3"),
        (["--elements", "20"], "0,1,2,3", "RIS-OMA, K = 20, B0 = 2"),
    ],
)
def test_rates_config_file_is_honoured_and_flags_override_it(tmp_path, capsys, flags, phases, title):
    (tmp_path / "room.toml").write_text(ROOM_TOML)
    args = ["--positions", EXAMPLE[1], "--phases", phases, "--powers", "3,2,0", "--config", str(tmp_path / "room.toml")]
    assert cli.main(["room", "rates", *args, *flags]) == 0, capsys.readouterr().err
    assert title in capsys.readouterr().out


@pytest.mark.parametrize(
    ("flags", "scheme", "elements"),
    [
        ([], "RIS-OMA", 30),
        (["--scheme", "Without-RIS-NOMA"], "Without-RIS-NOMA", 30),
        (["--elements", "10"], "RIS-OMA", 10),
    ],
)
def test_map_config_file_is_honoured_and_flags_override_it(tmp_path, monkeypatch, flags, scheme, elements):
    from risnoma.actors.room import plots

    seen = {}
    monkeypatch.setattr(plots, "room_map", lambda config, out: seen.update(config=config))
    (tmp_path / "room.toml").write_text(ROOM_TOML)
    assert (
        cli.main(["room", "map", "--config", str(tmp_path / "room.toml"), "--out", str(tmp_path / "m.png"), *flags])
        == 0
    )
    assert (seen["config"].scheme, seen["config"].elements, seen["config"].phase_bits) == (scheme, elements, 2)
