"""`risnoma up` as a user runs it: real processes on two cores, real Zenoh, no mocks.

Five runs, each checking several things of one `up` (a run costs ~10 s of start-up and a final
evaluation): one that must account for every transition (capture, predictor, the run folder);
one joined by an actor started by hand; one under mutual TLS and access rules, attacked with an
actor's certificate; one whose computing roles are killed one after another while a stranger
publishes garbage; one whose replay (twice) and router are killed. Each fault run must go on, lose
nothing acknowledged, name every restart and stop cleanly on Ctrl-C.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from risnoma.bus.role.options import read_status
from risnoma.bus.testing import free_port, plain_zenoh_config, small_system_config, transition_batch
from risnoma.bus.wire.codec import encode
from risnoma.bus.wire.messages import RunDims
from risnoma.deploy.up_config import up_command

pytestmark = [pytest.mark.timeout(600), pytest.mark.xdist_group("system")]

TEST_CONFIG = small_system_config()


def _processes_with(marker: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                if marker.encode() in (entry / "cmdline").read_bytes():
                    pids.append(int(entry.name))
            except OSError:
                pass
    return pids


def _up(tmp_path: Path, run: str, *flags: str, port: int = 0) -> subprocess.Popen:
    config = tmp_path / "system.toml"
    config.write_text(TEST_CONFIG)
    cmd = up_command(config, run, tmp_path / run, *flags, port=port or free_port())
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _finish(proc: subprocess.Popen, run: str, timeout: float = 540) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        for pid in _processes_with(run):
            os.kill(pid, signal.SIGKILL)
    return out


def _drive(proc: subprocess.Popen, run: str, tmp_path: Path, script=None, interrupt: bool = True):  # type: ignore[no-untyped-def]
    """Run `script()` (waits, kills, forged messages) against a running `up`, then Ctrl-C it (when
    `interrupt`) and wait for it to end; if anything fails, kill it and what it started. Returns
    its output, its summary.json ({} when it wrote none) and what `script` returned."""
    try:
        result = script() if script is not None else None
        if interrupt:
            proc.send_signal(signal.SIGINT)  # Ctrl-C, as a person would
    except BaseException:
        proc.kill()
        _finish(proc, run)
        raise
    out = _finish(proc, run)
    path = tmp_path / run / "summary.json"
    return out, (json.loads(path.read_text()) if path.exists() else {}), result


def _assert_capture_sound(capture: Path) -> set[str]:
    """The seeking reader loads the capture's summary (a cut file raises here); its topics."""
    from mcap.reader import make_reader

    with open(capture, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None, f"{capture} has no summary"
    return {ch.topic for ch in summary.channels.values()}


def _assert_stopped_cleanly(summary: dict) -> None:
    for name, record in summary["stops"].items():
        assert record["clean"] and record["exit"] == 0, (name, record)


def test_up_accounts_for_every_transition(tmp_path):
    run = f"sys{os.getpid()}"
    capture = tmp_path / "run.mcap"
    proc = _up(
        tmp_path,
        run,
        "--actors",
        "2",
        "--updates",
        "150",
        "--capture",
        str(capture),
        "--predictor-flags=--n 20 --p 1 --d 0 --q 0 --epochs 10",
        "--no-view",
    )
    out, summary, _ = _drive(proc, run, tmp_path, interrupt=False)
    assert proc.returncode == 0, out
    t = summary["transitions"]
    assert t["adds_up"], summary
    for ident, actor in summary["actors"].items():
        assert actor["sent"] > 0 and actor["sent"] == actor["received"], (ident, actor)
        assert len(actor["weights_versions"]) >= 2, (ident, actor)
    assert t["received"] == sum(a["sent"] for a in summary["actors"].values())
    assert t["rejected_messages"] == 0
    budget = summary["budget"]  # counted from when both actors were producing
    assert budget["at_start"]["sent"] > 0 and budget["at_end"]["updates"] - budget["at_start"]["updates"] >= 150
    assert summary["final_evaluation"] is not None and summary["trajectory_figure"]
    # The run folder traces what made it, and the learner's curves survive the run.
    record = json.loads((tmp_path / run / "run.json").read_text())
    assert record["config"]["replay"]["capacity"] == 20000 and record["versions"]["torchrl"]
    assert (tmp_path / run / "learner" / "scalars" / "loss.csv").read_text().strip()
    evals = [json.loads(line) for line in (tmp_path / run / "eval.jsonl").read_text().splitlines()]
    assert evals and all("endpoints_source" in e and "sum_rate" in e["mean"] for e in evals)
    # The predictor's candidates were ranked under the learned policy (Algorithm 2's last line).
    optimal = json.loads((tmp_path / run / "optimal_endpoints.json").read_text())
    assert optimal["candidates"] == len(optimal["sets"]) == 20 and summary["optimal_pair"]["line"]
    # No fault injected: nothing restarted, every role stopped cleanly, the run is OK.
    assert summary["ok"] and summary["problems"] == [], summary["problems"]
    assert not any(summary["restarts"].values()), summary["restarts"]
    _assert_stopped_cleanly(summary)
    # Every local role's memory is in the summary, and the fork server's; the byte movers load no
    # torch (~700 MB each); the roles forked from the server share its torch instead of a copy each.
    pss = summary["pss_mb"]
    assert set(pss) == set(summary["stops"]) | {"fork-server"}, pss
    assert pss["router-0"] < 100 and pss["recorder-0"] < 150, pss
    assert pss["actor-0"] < 300 and pss["actor-1"] < 300, pss
    assert summary["startup_s"] > 0
    # The replay's checkpoint at stop is there and loads, holding what the replay stored.
    from risnoma.policy.room_config import RoomConfig
    from risnoma.replay.buffer import PrioritizedReplay
    from risnoma.replay.config import ReplayConfig

    room = RoomConfig(elements=20)
    replay = PrioritizedReplay(ReplayConfig(capacity=20000), RunDims(room.obs_dim, room.nvec))
    replay.load(tmp_path / run / "replay")
    assert len(replay) == t["stored"] > 0
    # The capture is a finished MCAP file and holds every kind of key.
    topics = _assert_capture_sound(capture)
    prefix = f"risnoma/{run}/"
    kinds = {
        t[len(prefix) :].split("/")[0]
        + ("/" + t[len(prefix) :].split("/")[1] if t[len(prefix) :].startswith("replay/") else "")
        for t in topics
    }
    for kind in (
        "transitions",
        "replay/demand",
        "replay/batches",
        "replay/priorities",
        "weights",
        "predictor",
        "metrics",
    ):
        assert kind in kinds, (kind, sorted(topics))
    assert not _processes_with(run), "processes left behind"


def _counter(status: Path, name: str, counter: str) -> int:
    doc = read_status(status / f"{name}.json") or {}
    return int(doc.get("counters", {}).get(counter, 0))


def _accepted(status: Path, name: str, actor: str) -> int:
    """What the replay `name` stored from actor id `actor` (its status file's accepted_by_actor)."""
    doc = read_status(status / f"{name}.json") or {}
    return int(doc.get("counters", {}).get("accepted_by_actor", {}).get(actor, 0))


def _wait_for(proc: subprocess.Popen, what: str, cond, timeout: float = 240) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while not cond():
        assert proc.poll() is None, f"`risnoma up` ended while waiting for {what}:\n{proc.communicate()[0]}"
        assert time.monotonic() < deadline, f"no {what} within {timeout:.0f} s"
        time.sleep(0.5)


def test_an_actor_joins_a_running_system_with_a_free_id(tmp_path):
    """`risnoma actor` started by hand against a running `up` (as from another host): it takes the
    free id 1 through liveliness, its Ape-X epsilon is id 1's, the replay takes all it sends, the
    live view and the summary count it, and nothing else restarts."""
    run = f"join{os.getpid()}"
    port = free_port()
    proc = _up(tmp_path, run, "--actors", "1", "--minutes", "8", "--no-predictor", "--no-view", port=port)
    status = tmp_path / run / "status"
    joiner_status = tmp_path / "joiner.json"

    def script() -> dict:
        _wait_for(proc, "batch from actor 0", lambda: _counter(status, "actor-0.1", "sent_batches") > 0)
        joiner = subprocess.run(
            [
                sys.executable,
                "-m",
                "risnoma.deploy.cli",
                "actor",
                "--config",
                str(tmp_path / "system.toml"),
                "--connect",
                f"tcp/127.0.0.1:{port}",
                "--run",
                run,
                "--status-file",
                str(joiner_status),
                "--max-steps",
                "40",
            ],
            capture_output=True,
            text=True,
            timeout=180,
        )
        assert joiner.returncode == 0, joiner.stdout[-3000:] + joiner.stderr[-3000:]
        joined = read_status(joiner_status)["counters"]  # type: ignore[index]
        assert joined["epsilon"] == pytest.approx(0.4**2)  # id 1 of the planned 8, whatever else runs
        _wait_for(  # the replay's count of what it stored from id 1 (not a race with actor 0's sending)
            proc,
            "the joiner's transitions in the replay",
            lambda: _accepted(status, "replay-0.1", "1") >= joined["sent_transitions"],
        )
        return joined

    out, summary, joined = _drive(proc, run, tmp_path, script)
    assert proc.returncode == 0, out
    assert summary["ok"], summary["problems"]
    assert summary["actors_joined"] == ["0", "1"]
    assert summary["external_actors"]["1"]["received"] == joined["sent_transitions"] > 0
    assert summary["actors"]["0"]["sent"] == summary["actors"]["0"]["received"]
    assert not any(summary["restarts"].values())
    assert not _processes_with(run), "processes left behind"


def test_the_system_runs_under_secure_and_an_actor_certificate_cannot_send_weights(tmp_path):
    """`up --secure DIR`: every role with its own certificate under the router's access rules, the
    run accounts for every transition; a client holding the actor's certificate puts garbage on the
    weights key (never delivered: the actor rejects nothing) and on a transitions key (delivered,
    rejected and counted by the replay)."""
    from risnoma.bus.net.secure import init
    from risnoma.bus.net.session import BusConfig, BusSecurity, open_session

    certs = tmp_path / "certs"
    init(certs)
    run, port = f"secure{os.getpid()}", free_port()
    capture = tmp_path / "secure.mcap"
    proc = _up(
        tmp_path,
        run,
        "--actors",
        "1",
        "--updates",
        "150",
        "--no-predictor",
        "--no-view",
        "--capture",
        str(capture),
        "--capture-exclude",
        "replay/batches/**",
        "--secure",
        str(certs),
        "--no-fork",
        port=port,
    )  # and each role its own interpreter (the other system tests fork them)
    status = tmp_path / run / "status"

    def script() -> None:
        _wait_for(proc, "batch from actor 0", lambda: _counter(status, "actor-0.1", "sent_batches") > 0)
        bus = BusConfig(connect=[f"tls/127.0.0.1:{port}"], run=run, security=BusSecurity(secure=str(certs)))
        with open_session(bus, "actor") as session:
            session.put(f"risnoma/{run}/weights", b"\x00forged weights\xff" * 10)
            session.put(f"risnoma/{run}/transitions/stranger", b"\x00garbage\xff" * 10)
            _wait_for(
                proc, "rejection of the transitions garbage", lambda: _counter(status, "replay-0.1", "rejected") >= 1
            )

    out, summary, _ = _drive(proc, run, tmp_path, script, interrupt=False)  # it ends at --updates 150
    assert proc.returncode == 0, out
    assert summary["ok"] and summary["transitions"]["adds_up"], summary["problems"]
    assert json.loads((tmp_path / run / "run.json").read_text())["router"] == f"tls/127.0.0.1:{port}"
    actor = summary["actors"]["0"]
    assert actor["sent"] > 0 and actor["sent"] == actor["received"] and len(actor["weights_versions"]) >= 2, actor
    assert _counter(status, "actor-0.1", "weights_rejected") == 0  # the forged put never reached it
    assert summary["transitions"]["rejected_messages"] == 1
    assert "fork-server" not in summary["pss_mb"] and summary["pss_mb"]["actor-0"] > 300  # a torch of its own
    topics = _assert_capture_sound(capture)  # the recorder read everything under its certificate
    assert f"risnoma/{run}/weights" in topics and f"risnoma/{run}/transitions/0" in topics
    _assert_stopped_cleanly(summary)
    assert not _processes_with(run), "processes left behind"


def _command_pids(run: str, command: bytes) -> list[int]:
    """Processes of `run` whose command is `command` (recorder and predictor keep no status file)."""
    return [
        pid
        for pid in _processes_with(run)
        if command in Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").split()[2:4]
    ]


def test_roles_killed_and_a_stranger_the_run_goes_on(tmp_path):
    """One run, the roles that compute killed one after another and a stranger on the bus:
    - actor 1 SIGKILLed: `up` restarts it and it sends again; the replay keeps serving;
    - a stranger publishes garbage and a wrongly shaped batch on a transitions key: rejected, counted;
    - the recorder, the predictor and the learner SIGKILLed: each restarted, the learner resumes
      from its checkpoint and trains on, the cut capture part keeps a readable prefix and the next
      part is a complete file;
    then Ctrl-C stops every role cleanly; every restart is named and makes it a failed run (exit 1)."""
    import zenoh

    from risnoma.bus.capture.reading import Capture

    run, port = f"roles{os.getpid()}", free_port()
    capture = tmp_path / "k.mcap"
    proc = _up(
        tmp_path,
        run,
        "--actors",
        "2",
        "--minutes",
        "8",
        "--capture",
        str(capture),
        "--capture-exclude",
        "replay/batches/**",
        "--predictor-flags=--n 20 --p 1 --d 0 --q 0 --epochs 10",
        "--no-view",
        port=port,
    )
    status = tmp_path / run / "status"

    def script() -> int:
        # An actor killed, a stranger's garbage.
        _wait_for(proc, "batch from actor 1", lambda: _counter(status, "actor-1.1", "sent_batches") > 0)
        os.kill(read_status(status / "actor-1.1.json")["pid"], signal.SIGKILL)
        updates_at_kill = _counter(status, "learner-0.1", "updates")
        with zenoh.open(plain_zenoh_config(f"tcp/127.0.0.1:{port}")) as session:
            key = f"risnoma/{run}/transitions/stranger"
            session.put(key, b"\x00garbage\xff" * 10)
            session.put(key, encode(transition_batch(8, RunDims(obs_dim=5, nvec=(8, 5)))))
            _wait_for(
                proc, "rejection of the stranger's messages", lambda: _counter(status, "replay-0.1", "rejected") >= 2
            )
        _wait_for(proc, "batch from the restarted actor 1", lambda: _counter(status, "actor-1.2", "sent_batches") > 0)
        _wait_for(
            proc, "updates after the kill", lambda: _counter(status, "learner-0.1", "updates") >= updates_at_kill + 50
        )
        # The recorder, the predictor and the learner killed.
        _wait_for(proc, "learner updates", lambda: _counter(status, "learner-0.1", "updates") > 100)
        _wait_for(proc, "a capture of some size", lambda: capture.exists() and capture.stat().st_size > 1_000_000)
        for pid in _command_pids(run, b"record") + _command_pids(run, b"predictor"):
            os.kill(pid, signal.SIGKILL)
        os.kill(read_status(status / "learner-0.1.json")["pid"], signal.SIGKILL)
        _wait_for(
            proc,
            "the restarted learner training",
            lambda: _counter(status, "learner-0.2", "updates") > _counter(status, "learner-0.1", "updates") + 50,
        )
        _wait_for(
            proc,
            "the second capture part",
            lambda: capture.with_name("k.2.mcap").exists() and capture.with_name("k.2.mcap").stat().st_size > 100_000,
        )
        return updates_at_kill

    out, summary, updates_at_kill = _drive(proc, run, tmp_path, script)
    # Restarted roles make a failed run: exit 1, and the summary says which and why.
    assert proc.returncode == 1, out
    assert "FAILED RUN" in out and "actor-1 crashed (killed by SIGKILL)" in out, out
    assert not summary["ok"]
    crashed = {p.split(" crashed")[0] for p in summary["problems"]}
    assert crashed == {"actor-1", "recorder-0", "learner-0", "predictor-0"}, summary["problems"]
    assert all("crashed (killed by SIGKILL)" in p for p in summary["problems"]), summary["problems"]
    _assert_stopped_cleanly(summary)  # Ctrl-C stopped every role cleanly
    assert summary["actors"]["1"]["restarts"] >= 1
    assert summary["transitions"]["rejected_messages"] >= 2
    assert summary["learner"]["updates"] >= updates_at_kill + 50  # the replay kept serving
    assert summary["transitions"]["stored"] == min(summary["transitions"]["received"], 20000)
    assert summary["transitions"]["adds_up"] and summary["transitions"]["lost"] == 0
    assert summary["final_evaluation"] is not None
    cut = Capture(capture)
    assert sum(1 for _ in cut.records()) > 10 and cut.truncated  # all but its last chunk
    _assert_capture_sound(capture.with_name("k.2.mcap"))
    assert not _processes_with(run), "processes left behind"


def test_replay_and_router_killed_nothing_acknowledged_is_lost(tmp_path):
    """At least once through the whole system, one run:
    - the replay SIGKILLed twice (no checkpoint since the start), restarted by `up` each time from
      its log; the actors re-send what it had not acknowledged;
    - then the router SIGKILLed (every byte goes through it): `up` restarts it on the same
      endpoint, every role's client session reconnects by itself, the learner trains on.
    Every transition sent is stored exactly once, none acknowledged is lost, no actor restarts; the
    run reports exactly those crashes (exit 1)."""
    run, port = f"alo{os.getpid()}", free_port()
    proc = _up(tmp_path, run, "--actors", "2", "--minutes", "8", "--no-predictor", "--no-view", port=port)
    status = tmp_path / run / "status"

    def router_pids() -> list[int]:  # the router's command line names its endpoint after --listen, not the run
        listen = f"--listen tcp/127.0.0.1:{port}".encode()
        found = []
        for pid in _processes_with(f"127.0.0.1:{port}"):
            try:
                if listen in Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" "):
                    found.append(pid)
            except OSError:
                pass
        return found

    def script() -> None:
        for k in (1, 2):
            _wait_for(
                proc, f"replay incarnation {k} storing", lambda k=k: _counter(status, f"replay-0.{k}", "inserts") > 2000
            )
            os.kill(read_status(status / f"replay-0.{k}.json")["pid"], signal.SIGKILL)
        _wait_for(
            proc,
            "the third replay storing",
            lambda: (
                _counter(status, "replay-0.3", "log_replayed") > 0
                and _counter(status, "replay-0.3", "inserts") > _counter(status, "replay-0.2", "inserts") + 1000
            ),
        )
        updates = _counter(status, "learner-0.1", "updates")
        _wait_for(proc, "updates after the kills", lambda: _counter(status, "learner-0.1", "updates") >= updates + 30)
        # The router.
        pids = router_pids()
        assert len(pids) == 1, pids
        os.kill(pids[0], signal.SIGKILL)
        sent = {i: _counter(status, f"actor-{i}.1", "sent_transitions") for i in (0, 1)}
        updates = _counter(status, "learner-0.1", "updates")
        _wait_for(proc, "a new router", lambda: (p := router_pids()) and p[0] != pids[0], timeout=60)
        for i in (0, 1):
            _wait_for(
                proc,
                f"actor {i}'s transitions acknowledged after the restart",
                lambda i=i: _counter(status, f"actor-{i}.1", "acked_transitions") > sent[i] + 2000,
            )
        _wait_for(proc, "updates after the restart", lambda: _counter(status, "learner-0.1", "updates") >= updates + 50)

    out, summary, _ = _drive(proc, run, tmp_path, script)
    assert proc.returncode == 1, out
    assert "replay-0 crashed (killed by SIGKILL)" in out and "router-0 crashed (killed by SIGKILL)" in out, out
    crashed = [p.split(" crashed")[0] for p in summary["problems"]]
    assert sorted(set(crashed)) == ["replay-0", "router-0"], summary["problems"]
    assert all("crashed (killed by SIGKILL)" in p for p in summary["problems"]), summary["problems"]
    restarted = {role for role, n in summary["restarts"].items() if n}
    assert restarted == {"replay-0", "router-0"}, summary["restarts"]
    for ident, actor in summary["actors"].items():
        assert actor["sent"] > 0 and actor["sent"] == actor["received"] == actor["acknowledged"], (ident, actor)
        assert actor["lost"] == 0 and actor["restarts"] == 0, (ident, actor)
    assert summary["transitions"]["lost"] == 0 and summary["transitions"]["adds_up"]
    assert sum(a["resent_batches"] for a in summary["actors"].values()) > 0
    _assert_stopped_cleanly(summary)
    assert not _processes_with(run), "processes left behind"
