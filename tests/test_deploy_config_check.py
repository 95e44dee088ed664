"""`risnoma up` checks every role's table of its configuration file before it starts anything: a
bad value is one line naming the file, the table and the field, exit 2, no process started."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import forked
import pytest
import tomli_w

from risnoma.bus.role.options import ConfigFileError
from risnoma.deploy.up_config import check_tables

DEPLOY = Path(__file__).parents[1] / "deploy" / "local.toml"


def _config(tmp_path: Path, section: str, key: str, value: object) -> Path:
    data = tomllib.loads(DEPLOY.read_text())
    data.setdefault(section, {})[key] = value
    path = tmp_path / "bad.toml"
    path.write_bytes(tomli_w.dumps(data).encode())
    return path


def test_the_shipped_configuration_passes() -> None:
    check_tables(DEPLOY)


@pytest.mark.parametrize(
    ("section", "key", "value", "named"),
    [
        ("room", "observation", "everything", "room.observation"),
        ("room", "elements", 21, "room.elements"),
        ("actor", "explore", "greedy", "explore"),
        ("actor", "uniform_share", 1.5, "uniform_share"),
        ("actor", "demo_envs", -1, "demo_envs"),
        ("actor", "demo_allocation", "best", "demo_allocation"),
        ("learner", "demo_weight", -0.5, "demo_weight"),
        ("learner", "demo_priority", -1.0, "demo_priority"),
        ("learner", "n_steps", 0, "n_steps"),
        ("learner", "branch_loss", "mean", "branch_loss"),
        ("actor", "epsilons", 0.1, "epsilons"),
        ("learner", "gamma", 1.5, "gamma"),
        ("learner", "algo", "rainbow", "algo"),
    ],
)
def test_a_bad_value_is_named(tmp_path: Path, section: str, key: str, value: object, named: str) -> None:
    path = _config(tmp_path, section, key, value)
    with pytest.raises(ConfigFileError, match=named) as info:
        check_tables(path)
    assert str(path) in str(info.value)


def test_phase_alignment_without_the_channel_observation_is_named(tmp_path: Path) -> None:
    data = tomllib.loads(DEPLOY.read_text())
    data["learner"]["phase_alignment"] = True
    data["room"]["observation"] = "base"
    path = tmp_path / "bad.toml"
    path.write_bytes(tomli_w.dumps(data).encode())
    with pytest.raises(ConfigFileError, match="learner.phase_alignment needs room.observation"):
        check_tables(path)
    # `risnoma train` reads the same file: one line naming both keys, exit 2, no traceback
    train = forked.run(["train", "--config", str(path), "--frames", "100"], tmp_path / "train.log", timeout=120)
    assert train.returncode == 2 and "learner.phase_alignment needs room.observation" in train.output()
    assert "Traceback" not in train.output()
    data["room"]["observation"] = "channel"
    data["learner"]["moves_first"] = False
    path.write_bytes(tomli_w.dumps(data).encode())
    with pytest.raises(ConfigFileError, match="phase_alignment needs moves_first"):
        check_tables(path)


def test_up_refuses_it_before_starting_anything(tmp_path: Path) -> None:
    path = _config(tmp_path, "actor", "explore", "greedy")
    out = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, "-m", "risnoma.deploy.cli", "up", "--config", str(path), "--out", str(out), "--port", "0"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2
    assert "explore must be one of" in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert not out.exists()  # no run folder, no log: nothing started


def test_the_check_needs_no_torch() -> None:
    code = (
        "import sys; from risnoma.deploy.up_config import check_tables; "
        f"check_tables({str(DEPLOY)!r}); print('torch' in sys.modules)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"
