"""bench/_harness.py: a benchmark's child is stopped with everything it started, at the wall cap
and when the benchmark itself is interrupted; `--set` values land in the configuration."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
import tomllib
from pathlib import Path

import pytest

BENCH = Path(__file__).parents[1] / "bench"
pytestmark = pytest.mark.xdist_group("processes")

# A child that starts a grandchild in its own group and ignores SIGINT: only a SIGKILL to the
# group after the grace period stops both; it writes both pids first.
_STUBBORN = textwrap.dedent("""
    import signal, subprocess, sys, time
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    grandchild = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    open(sys.argv[1], "w").write(f"{grandchild.pid}\\n")
    time.sleep(600)
""")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by its parent) counts as gone
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split()[2] != "Z"


def _wait_for(path: Path) -> int:
    for _ in range(200):
        if path.exists() and path.read_text().strip():
            return int(path.read_text())
        time.sleep(0.05)
    raise AssertionError(f"{path} never written")


def _bench_python(code: str) -> list[str]:
    return [sys.executable, "-c", f"import sys; sys.path.insert(0, {str(BENCH)!r}); " + code]


@pytest.mark.timeout(60)
def test_the_cap_stops_the_child_and_what_it_started(tmp_path: Path) -> None:
    pids = tmp_path / "pids"
    (tmp_path / "stubborn.py").write_text(_STUBBORN)
    code = (
        f"from _harness import run_capped; import sys; "
        f"rc, wall = run_capped([sys.executable, {str(tmp_path / 'stubborn.py')!r}, {str(pids)!r}], "
        f"open({str(tmp_path / 'log')!r}, 'w'), cap_s=2, grace_s=1); print(rc)"
    )
    out = subprocess.run(_bench_python(code), capture_output=True, text=True, timeout=50)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(-signal.SIGKILL)  # it ignored the SIGINT: killed after the grace
    assert not _alive(_wait_for(pids))


@pytest.mark.timeout(60)
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_benchmark_leaves_no_process(tmp_path: Path, signum: int) -> None:
    pids = tmp_path / "pids"
    (tmp_path / "stubborn.py").write_text(_STUBBORN)
    code = (
        f"from _harness import run_capped, stop_on_signals; import sys; stop_on_signals(); "
        f"run_capped([sys.executable, {str(tmp_path / 'stubborn.py')!r}, {str(pids)!r}], "
        f"open({str(tmp_path / 'log')!r}, 'w'), cap_s=300, grace_s=1)"
    )
    # started with SIGINT ignored, as a shell's background job is: the harness must still stop on it
    bench = subprocess.Popen(
        _bench_python(code),
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    grandchild = _wait_for(pids)
    bench.send_signal(signum)
    _, err = bench.communicate(timeout=40)
    assert bench.returncode != 0 and "KeyboardInterrupt" in err
    assert not _alive(grandchild)


def test_settings_land_in_the_written_configuration(tmp_path: Path) -> None:
    sys.path.insert(0, str(BENCH))
    try:
        import _harness as harness
    finally:
        sys.path.remove(str(BENCH))
    path = harness.write_config(
        tmp_path / "c.toml", ["actor.explore=branch", "room.elements=30", "learner.hidden=[64]"], {"actor": {"seed": 4}}
    )
    data = tomllib.loads(path.read_text())
    assert data["actor"]["explore"] == "branch" and data["actor"]["seed"] == 4
    assert data["room"]["elements"] == 30 and data["learner"]["hidden"] == [64]
    assert data["replay"] == tomllib.loads(harness.DEPLOY.read_text())["replay"]  # the rest as in deploy/local.toml
    with pytest.raises(SystemExit, match="SECTION.KEY=VALUE"):
        harness.override({}, "explore=branch")
