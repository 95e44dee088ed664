"""The supervisor of `risnoma up` with fake children (real processes): exactly one SIGTERM per
child at stop, how each child stopped recorded, and restarts and unclean stops reported as the
problems that make a run fail."""

from __future__ import annotations

import sys
import textwrap
import time
from pathlib import Path

import pytest

from risnoma.deploy.supervisor import Child, Supervisor

pytestmark = pytest.mark.xdist_group("processes")  # starts processes: all such tests share one worker

# A child that counts the SIGTERMs it gets (one line per signal in its count file) and takes
# half a second to stop, so that a second signal sent on the heels of the first is counted.
COUNTING = textwrap.dedent("""
    import signal, sys, time
    count, stop = sys.argv[1], []
    def on_term(signum, frame):
        with open(count, "a") as f:
            f.write("TERM\\n")
        stop.append(time.monotonic())
    signal.signal(signal.SIGTERM, on_term)
    print("up and " + "running", flush=True)
    while not stop:
        time.sleep(0.01)
    time.sleep(0.5)
    sys.exit(0)
""")
IGNORES_TERM = (
    "import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
    "print('up and ' + 'running', flush=True)\ntime.sleep(60)\n"
)
CRASHES = (
    "import sys\nprint('up and ' + 'running', flush=True)\n"
    "raise RuntimeError('index 5 is out of bounds for dimension 2 with size 5')\n"
)


class FakeChild(Child):
    """A `Child` that runs a Python snippet instead of a risnoma role."""

    def __init__(self, name: str, code: str, log_dir: Path, *args: str) -> None:
        super().__init__(name, "0", list(args), log_dir, status=False)
        self.code = code

    def cmdline(self, argv: list[str]) -> list[str]:
        return [sys.executable, "-c", self.code, *argv]


def _wait_ready(child: Child, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while b"up and running" not in (child.log_path.read_bytes() if child.log_path.exists() else b""):
        assert time.monotonic() < deadline, f"{child.name} did not start"
        time.sleep(0.05)


def test_every_child_gets_exactly_one_sigterm(tmp_path: Path) -> None:
    sup = Supervisor(tmp_path / "status")
    counts = [tmp_path / f"count{i}" for i in range(3)]
    children = [sup.add(FakeChild(f"fake{i}", COUNTING, tmp_path / "logs", str(counts[i]))) for i in range(3)]
    for c in children:
        _wait_ready(c)
    sup.stop([c.role for c in children], timeout_s=20)
    sup.stop([c.role for c in children], timeout_s=20)  # a second stop (up's clean-up) sends nothing
    for c, count in zip(children, counts, strict=True):
        assert count.read_text().splitlines() == ["TERM"], c.name
        assert c.stop_record == {"exit": 0, "clean": True, "why": "stopped cleanly"}
    assert sup.problems() == []


def test_a_child_that_will_not_stop_is_killed_and_reported(tmp_path: Path) -> None:
    sup = Supervisor(tmp_path / "status")
    stubborn = sup.add(FakeChild("stubborn", IGNORES_TERM, tmp_path / "logs"))
    _wait_ready(stubborn)
    sup.stop(["stubborn"], timeout_s=1)
    record = stubborn.stop_record
    assert record is not None
    assert record["clean"] is False and record["exit"] == -9 and "did not stop within 1 s" in record["why"]
    assert any("stubborn-0 did not stop" in p for p in sup.problems())


def test_a_crash_and_its_restart_are_problems_with_the_reason_and_the_log(tmp_path: Path) -> None:
    sup = Supervisor(tmp_path / "status", max_backoff_s=0.1)
    child = sup.add(FakeChild("crashy", CRASHES, tmp_path / "logs"))
    child.backoff_s = 0.05
    deadline = time.monotonic() + 30
    while child.restarts < 1:
        assert time.monotonic() < deadline, "no restart"
        sup.poll()
        time.sleep(0.05)
    sup.stop(["crashy"], timeout_s=5)
    problems = sup.problems()
    assert problems and all("crashy-0 crashed (exited with 1: RuntimeError: index 5" in p for p in problems[:1])
    assert str(child.log_path) in problems[0] and "restarted" in problems[0]
    assert any("RuntimeError: index 5" in e and str(child.log_path) in e for e in sup.events)
