"""`risnoma room rates | map` from the shell."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from deploy import cli

RISNOMA = [sys.executable, "-m", "deploy.cli"]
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


@pytest.mark.parametrize(("args", "message"), [
    (["--positions", "1.5,2.0;4.05,5.45;6.95,5.45", "--phases", "0,2,4,6", "--powers", "3,2,0"], "inside an obstacle"),
    (["--positions", "9,1;4.05,5.45;6.95,5.45", "--phases", "0,2,4,6", "--powers", "3,2,0"], "outside the room"),
    (["--positions", "1,1;2", "--phases", "0,2,4,6", "--powers", "3,2,0"], "--positions"),
    ([*EXAMPLE[:4], "--powers", "3,2,9"], "power levels"),
    ([*EXAMPLE, "--scheme", "NOPE"], "scheme"),
    ([*EXAMPLE, "--elements", "22"], "elements"),
])
def test_rates_clear_errors(args, message, capsys):
    assert cli.main(["room", "rates", *args]) == 2
    assert message in capsys.readouterr().err


def test_rates_table(capsys):
    assert cli.main(["room", "rates", *EXAMPLE]) == 0
    assert "sum-rate 0.4356" in capsys.readouterr().out


def test_map_writes_a_png(tmp_path):
    assert cli.main(["room", "map", "--out", str(tmp_path / "room.png")]) == 0
    assert (tmp_path / "room.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
