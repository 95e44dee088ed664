"""`risnoma up` under faults: real processes on two cores, real Zenoh, no mocks.

One run whose roles are killed one after another, every kind of role once (the replay twice), while
a stranger publishes garbage: it must go on, lose nothing acknowledged, name every restart and stop
cleanly on Ctrl-C (helpers: tests/up_harness.py).
"""

from __future__ import annotations

import os
import signal

import pytest
from up_harness import (
    assert_capture_sound,
    assert_stopped_cleanly,
    command_pids,
    counter,
    drive,
    processes_with,
    up,
    wait_for,
)

from risnoma.bus.role.options import read_status
from risnoma.bus.testing import free_port, plain_zenoh_config, transition_batch
from risnoma.bus.wire.codec import encode
from risnoma.bus.wire.messages import RunDims

pytestmark = [pytest.mark.timeout(900), pytest.mark.xdist_group("system")]


def test_every_role_killed_and_a_stranger_the_run_goes_on_and_loses_nothing_acknowledged(tmp_path):
    """One run, at least once through the whole system, its roles SIGKILLed one after another:
    - actor 1: `up` restarts it and it sends again; a stranger publishes garbage and a wrongly shaped
      batch on a transitions key: rejected, counted;
    - the replay twice: restarted each time from its checkpoint and log, the actors re-send what it
      had not acknowledged;
    - the router (every byte goes through it): restarted on the same endpoint, every role's client
      session reconnects by itself, the learner trains on;
    - the recorder, the predictor and the learner: each restarted, the learner resumes from its
      checkpoint and trains on, the cut capture part keeps a readable prefix and the next part is a
      complete file;
    then Ctrl-C stops every role cleanly. Every transition sent is stored exactly once and none
    acknowledged is lost (actor 0, never killed, restarted by none of the other kills: sent ==
    received == acknowledged); every restart is named and makes it a failed run (exit 1)."""
    import zenoh

    from risnoma.bus.capture.reading import Capture

    run, port = f"faults{os.getpid()}", free_port()
    capture = tmp_path / "k.mcap"
    proc = up(
        tmp_path,
        run,
        "--actors",
        "2",
        "--minutes",
        "15",  # a cap only: the script's waits end the run (Ctrl-C), in 40-110 s here
        "--capture",
        str(capture),
        "--capture-exclude",
        "replay/batches/**",
        "--predictor-flags=--n 20 --p 1 --d 0 --q 0 --epochs 10",
        "--no-view",
        port=port,
    )
    status = tmp_path / run / "status"

    def router_pids() -> list[int]:  # the router's command line names its endpoint after --listen, not the run
        return processes_with(f"--listen tcp/127.0.0.1:{port}")

    def script() -> int:
        # An actor killed, a stranger's garbage.
        wait_for(proc, "batch from actor 1", lambda: counter(status, "actor-1.1", "sent_batches") > 0)
        os.kill(read_status(status / "actor-1.1.json")["pid"], signal.SIGKILL)
        updates_at_kill = counter(status, "learner-0.1", "updates")
        with zenoh.open(plain_zenoh_config(f"tcp/127.0.0.1:{port}")) as session:
            key = f"risnoma/{run}/transitions/stranger"
            session.put(key, b"\x00garbage\xff" * 10)
            session.put(key, encode(transition_batch(8, RunDims(obs_dim=5, nvec=(8, 5)))))
            wait_for(
                proc, "rejection of the stranger's messages", lambda: counter(status, "replay-0.1", "rejected") >= 2
            )
        wait_for(proc, "batch from the restarted actor 1", lambda: counter(status, "actor-1.2", "sent_batches") > 0)
        wait_for(
            proc, "updates after the kill", lambda: counter(status, "learner-0.1", "updates") >= updates_at_kill + 50
        )
        # The replay, twice.
        for k in (1, 2):  # the second storing what the actors sent it, beyond what it read back from the log
            least = 500 if k == 1 else counter(status, "replay-0.1", "inserts") + 300
            wait_for(
                proc,
                f"replay incarnation {k} storing",
                lambda k=k, least=least: counter(status, f"replay-0.{k}", "inserts") > least,
            )
            os.kill(read_status(status / f"replay-0.{k}.json")["pid"], signal.SIGKILL)
        wait_for(
            proc,
            "the third replay storing",
            lambda: (
                counter(status, "replay-0.3", "log_replayed") > 0
                and counter(status, "replay-0.3", "inserts") > counter(status, "replay-0.2", "inserts") + 300
            ),
        )
        updates = counter(status, "learner-0.1", "updates")
        wait_for(proc, "updates after the kills", lambda: counter(status, "learner-0.1", "updates") >= updates + 30)
        # The router.
        pids = router_pids()
        assert len(pids) == 1, pids
        os.kill(pids[0], signal.SIGKILL)
        actors = ("actor-0.1", "actor-1.2")
        sent = {a: counter(status, a, "sent_transitions") for a in actors}
        updates = counter(status, "learner-0.1", "updates")
        wait_for(proc, "a new router", lambda: (p := router_pids()) and p[0] != pids[0], timeout=60)
        for a in actors:
            wait_for(
                proc,
                f"{a}'s transitions acknowledged after the restart",
                lambda a=a: counter(status, a, "acked_transitions") > sent[a] + 320,  # 5 batches
            )
        wait_for(proc, "updates after the restart", lambda: counter(status, "learner-0.1", "updates") >= updates + 50)
        # The recorder, the predictor and the learner.
        wait_for(proc, "a capture of some size", lambda: capture.exists() and capture.stat().st_size > 1_000_000)
        for pid in command_pids(run, b"record") + command_pids(run, b"predictor"):
            os.kill(pid, signal.SIGKILL)
        os.kill(read_status(status / "learner-0.1.json")["pid"], signal.SIGKILL)
        wait_for(
            proc,
            "the restarted learner training",
            lambda: counter(status, "learner-0.2", "updates") > counter(status, "learner-0.1", "updates") + 50,
        )
        wait_for(
            proc,
            "the second capture part",
            lambda: capture.with_name("k.2.mcap").exists() and capture.with_name("k.2.mcap").stat().st_size > 100_000,
        )
        return updates_at_kill

    out, summary, updates_at_kill = drive(proc, run, tmp_path, script)
    # Restarted roles make a failed run: exit 1, and the summary says which and why.
    assert proc.returncode == 1, out
    assert "FAILED RUN" in out and "actor-1 crashed (killed by SIGKILL)" in out, out
    assert "replay-0 crashed (killed by SIGKILL)" in out and "router-0 crashed (killed by SIGKILL)" in out, out
    assert not summary["ok"]
    killed = {"actor-1", "replay-0", "router-0", "recorder-0", "predictor-0", "learner-0"}
    assert {p.split(" crashed")[0] for p in summary["problems"]} == killed, summary["problems"]
    assert all("crashed (killed by SIGKILL)" in p for p in summary["problems"]), summary["problems"]
    # Exactly the roles killed were restarted, each once for each kill.
    assert {role: n for role, n in summary["restarts"].items() if n} == {
        **dict.fromkeys(killed - {"replay-0"}, 1),
        "replay-0": 2,
    }, summary["restarts"]
    assert_stopped_cleanly(summary)  # Ctrl-C stopped every role cleanly
    never_killed = summary["actors"]["0"]
    assert never_killed["sent"] > 0 and never_killed["sent"] == never_killed["received"] == never_killed["acknowledged"]
    assert never_killed["lost"] == 0 and never_killed["restarts"] == 0, never_killed
    assert summary["actors"]["1"]["restarts"] == 1 and summary["actors"]["1"]["lost"] == 0, summary["actors"]["1"]
    assert sum(a["resent_batches"] for a in summary["actors"].values()) > 0  # to the restarted replays
    assert summary["transitions"]["rejected_messages"] >= 2
    assert summary["learner"]["updates"] >= updates_at_kill + 50  # the replay kept serving
    assert summary["transitions"]["stored"] == min(summary["transitions"]["received"], 20000)
    assert summary["transitions"]["adds_up"] and summary["transitions"]["lost"] == 0
    assert summary["final_evaluation"] is not None
    cut = Capture(capture)
    assert sum(1 for _ in cut.records()) > 10 and cut.truncated  # all but its last chunk
    assert_capture_sound(capture.with_name("k.2.mcap"))
    assert not processes_with(run), "processes left behind"
