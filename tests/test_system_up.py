"""`risnoma up` as a user runs it: real processes on two cores, real Zenoh, no mocks.

Two runs, each checking several things of one `up` (a run costs ~10-15 s of start-up and a final
evaluation): one that must account for every transition (capture, predictor, the run folder);
one under mutual TLS and access rules, joined by an actor started by hand with the actor's
certificate and attacked with it. The runs with faults are in tests/test_system_faults.py; the helpers that
drive a run in tests/up_harness.py.
"""

from __future__ import annotations

import json
import os

import forked
import pytest
from up_harness import (
    accepted,
    assert_capture_sound,
    assert_stopped_cleanly,
    counter,
    drive,
    processes_with,
    up,
    versions,
    wait_for,
)

from risnoma.bus.role.options import read_status
from risnoma.bus.testing import free_port
from risnoma.bus.wire.messages import RunDims

pytestmark = [pytest.mark.timeout(600), pytest.mark.xdist_group("system")]


def test_up_accounts_for_every_transition(tmp_path):
    run = f"sys{os.getpid()}"
    capture = tmp_path / "run.mcap"
    proc = up(
        tmp_path,
        run,
        "--actors",
        "2",
        "--updates",
        "300",  # past the replay's error buffer (~140 updates on 320 transitions): the actors pace the learner
        "--capture",
        str(capture),
        "--predictor-flags=--n 20 --p 1 --d 0 --q 0 --epochs 10",
        "--no-view",
    )
    out, summary, _ = drive(proc, run, tmp_path, interrupt=False)
    assert proc.returncode == 0, out
    t = summary["transitions"]
    assert t["adds_up"], summary
    for ident, actor in summary["actors"].items():
        assert actor["sent"] > 0 and actor["sent"] == actor["received"], (ident, actor)
        assert len(actor["weights_versions"]) >= 2, (ident, actor)
    assert t["received"] == sum(a["sent"] for a in summary["actors"].values())
    assert t["rejected_messages"] == 0
    budget = summary["budget"]  # counted from when both actors were producing
    assert budget["at_start"]["sent"] > 0 and budget["at_end"]["updates"] - budget["at_start"]["updates"] >= 300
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
    assert_stopped_cleanly(summary)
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
    topics = assert_capture_sound(capture)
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
    assert not processes_with(run), "processes left behind"


def test_under_secure_an_actor_joins_and_an_actor_certificate_cannot_send_weights(tmp_path):
    """`up --secure DIR`: every role with its own certificate under the router's access rules, each
    in its own interpreter (`--no-fork`; the other system tests fork them). `risnoma actor` started
    by hand with the actor's certificate (as from another host) takes the free id 1 through
    liveliness, its Ape-X epsilon is id 1's, the replay takes all it sends, the summary counts it and
    nothing restarts. A client holding the actor's certificate puts garbage on the weights key (never
    delivered: the actor rejects nothing) and on a transitions key (delivered, rejected and counted by
    the replay)."""
    from risnoma.bus.net.secure import init
    from risnoma.bus.net.session import BusConfig, BusSecurity, open_session

    certs = tmp_path / "certs"
    init(certs)
    run, port = f"secure{os.getpid()}", free_port()
    capture = tmp_path / "secure.mcap"
    proc = up(
        tmp_path,
        run,
        "--actors",
        "1",
        "--minutes",
        "8",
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
    )
    status = tmp_path / run / "status"
    joiner_status = tmp_path / "joiner.json"

    def script() -> dict:
        wait_for(proc, "batch from actor 0", lambda: counter(status, "actor-0.1", "sent_batches") > 0)
        bus = BusConfig(connect=[f"tls/127.0.0.1:{port}"], run=run, security=BusSecurity(secure=str(certs)))
        with open_session(bus, "actor") as session:
            session.put(f"risnoma/{run}/weights", b"\x00forged weights\xff" * 10)
            session.put(f"risnoma/{run}/transitions/stranger", b"\x00garbage\xff" * 10)
            wait_for(
                proc, "rejection of the transitions garbage", lambda: counter(status, "replay-0.1", "rejected") >= 1
            )
        joiner = forked.run(  # `risnoma actor ...`, forked (tests/forked.py) rather than a fresh interpreter
            [
                "actor",
                "--config",
                str(tmp_path / "system.toml"),
                "--connect",
                f"tls/127.0.0.1:{port}",
                "--secure",
                str(certs),
                "--run",
                run,
                "--status-file",
                str(joiner_status),
                "--max-steps",
                "40",
            ],
            tmp_path / "joiner.log",
            timeout=180,
        )
        assert joiner.returncode == 0, joiner.output()[-3000:]
        joined = read_status(joiner_status)["counters"]  # type: ignore[index]
        assert joined["epsilon"] == pytest.approx(0.4**2)  # id 1 of the planned 8, whatever else runs
        wait_for(  # the replay's count of what it stored from id 1 (not a race with actor 0's sending)
            proc,
            "the joiner's transitions in the replay",
            lambda: accepted(status, "replay-0.1", "1") >= joined["sent_transitions"],
        )
        # Actor 0 acts with a second weights version before Ctrl-C. Waiting for learner updates alone
        # is a race: the replay paces the actors, so within its error buffer (~140 updates) the learner
        # can publish several versions while actor 0 makes nothing (CI of 2026-12-25: 320 sent, [1]).
        wait_for(proc, "actor 0 acting with a second weights version", lambda: len(versions(status, "actor-0.1")) >= 2)
        return joined

    out, summary, joined = drive(proc, run, tmp_path, script)
    assert proc.returncode == 0, out
    assert summary["ok"] and summary["transitions"]["adds_up"], summary["problems"]
    assert json.loads((tmp_path / run / "run.json").read_text())["router"] == f"tls/127.0.0.1:{port}"
    actor = summary["actors"]["0"]
    assert actor["sent"] > 0 and actor["sent"] == actor["received"] and len(actor["weights_versions"]) >= 2, actor
    assert summary["actors_joined"] == ["0", "1"]
    assert summary["external_actors"]["1"]["received"] == joined["sent_transitions"] > 0
    assert not any(summary["restarts"].values()), summary["restarts"]
    assert counter(status, "actor-0.1", "weights_rejected") == 0  # the forged put never reached it
    assert summary["transitions"]["rejected_messages"] == 1
    assert "fork-server" not in summary["pss_mb"] and summary["pss_mb"]["actor-0"] > 300  # a torch of its own
    topics = assert_capture_sound(capture)  # the recorder read everything under its certificate
    for key in ("weights", "transitions/0", "transitions/1"):
        assert f"risnoma/{run}/{key}" in topics, (key, sorted(topics))
    assert_stopped_cleanly(summary)
    assert not processes_with(run), "processes left behind"
