"""Free ids through liveliness (`bus.net.claim`) and the fleet view from the bus (`deploy.fleet`,
`risnoma status`): processes starting at once get distinct ids, a freed id is reused, a held id is
refused; the fleet lists who is alive with their latest metrics and shrugs off forged messages."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from risnoma.bus.net.claim import IdTaken, claim_id, held_ids
from risnoma.bus.net.keys import Keys
from risnoma.bus.net.session import BusConfig, open_session
from risnoma.bus.testing import free_port
from risnoma.bus.wire.codec import encode
from risnoma.bus.wire.messages import Metrics
from risnoma.deploy.fleet import Fleet

pytestmark = pytest.mark.xdist_group("processes")  # starts processes: all such tests share one worker

RUN = "claimtest"
KEYS = Keys(RUN)


def _wait(cond: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


class Router:
    def __init__(self) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.session = open_session(BusConfig(mode="router", connect=[], listen=[self.endpoint]))
        self.clients: list[zenoh.Session] = []

    def client(self) -> zenoh.Session:
        s = open_session(BusConfig(connect=[self.endpoint], run=RUN, shared_memory=False))
        self.clients.append(s)
        return s

    def close(self) -> None:
        for s in self.clients:
            try:
                s.close()
            except Exception:
                pass
        self.session.close()


@pytest.fixture
def router() -> Iterator[Router]:
    r = Router()
    yield r
    r.close()


def test_processes_claiming_at_once_get_distinct_ids_and_a_freed_id_is_reused(router: Router) -> None:
    sessions = [router.client() for _ in range(4)]
    got: dict[int, str] = {}
    tokens = {}

    def claim(i: int) -> None:
        got[i], tokens[i] = claim_id(sessions[i], KEYS, "actor", settle_s=0.3)

    threads = [threading.Thread(target=claim, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert sorted(got.values()) == ["0", "1", "2", "3"], got
    watcher = router.client()
    assert _wait(lambda: held_ids(watcher, KEYS, "actor") == {"0", "1", "2", "3"}, 5)
    # The holder of id 1 leaves (its session closes, as when a process dies): the next claim gets 1.
    leaving = next(i for i, v in got.items() if v == "1")
    sessions[leaving].close()
    assert _wait(lambda: "1" not in held_ids(watcher, KEYS, "actor"), 10)
    assert claim_id(router.client(), KEYS, "actor", settle_s=0.2)[0] == "1"


def test_an_explicit_id_is_refused_while_another_live_process_holds_it(router: Router) -> None:
    a, b = router.client(), router.client()
    ident, _token = claim_id(a, KEYS, "actor", "3")
    assert ident == "3"
    assert _wait(lambda: "3" in held_ids(b, KEYS, "actor"), 10)  # the claim has reached the router
    with pytest.raises(IdTaken, match="actor id 3 is held"):
        claim_id(b, KEYS, "actor", "3", wait_s=1.0)
    # A process of the old kind, with an alive token and no claim, holds its id too.
    alive = a.liveliness().declare_token(KEYS.alive("actor", "0"))
    assert _wait(lambda: "0" in held_ids(b, KEYS, "actor"), 5)
    assert claim_id(b, KEYS, "actor", settle_s=0.2)[0] == "1"
    alive.undeclare()


def test_fleet_lists_members_with_metrics_and_counts_forged_messages(router: Router) -> None:
    member, outsider, watcher = router.client(), router.client(), router.client()
    early = member.liveliness().declare_token(KEYS.alive("replay", "0"))  # there before the fleet looks
    assert _wait(lambda: any(r.ok for r in watcher.liveliness().get(KEYS.alive_all(), timeout=1.0)), 5)
    fleet = Fleet(watcher, KEYS)
    late = member.liveliness().declare_token(KEYS.alive("actor", "5"))
    assert _wait(
        lambda: {(m.role, m.ident) for m in fleet.members() if m.alive} == {("replay", "0"), ("actor", "5")}, 5
    )
    good = encode(Metrics("actor", "5", time.time(), {"steps_per_s": 123.0, "sent_transitions": 4096}))
    forged_who = encode(Metrics("learner", "0", time.time(), {"updates": 10**9}))  # claims to be someone else
    outsider.put(KEYS.metrics("actor", "5"), good)
    outsider.put(KEYS.metrics("actor", "5"), forged_who)  # taken as actor 5's (the key says who), not the learner's
    outsider.put(KEYS.metrics("actor", "5"), b"\x00garbage")
    outsider.put(KEYS.metrics("actor", "5"), b"x" * (1 << 20))
    outsider.put(KEYS.metrics("actor", "5"), good)
    assert _wait(
        lambda: fleet.rejected >= 2 and any(m.metrics.get("sent_transitions") == 4096 for m in fleet.members()), 5
    )
    assert ("learner", "0") not in {(m.role, m.ident) for m in fleet.members()}
    late.undeclare()
    assert _wait(lambda: not next(m for m in fleet.members() if m.role == "actor").alive, 5)
    assert fleet.ever("actor") == ["5"]
    fleet.close()
    early.undeclare()


def test_status_command_prints_the_fleet_as_json(router: Router, tmp_path: Path) -> None:
    member = router.client()
    token = member.liveliness().declare_token(KEYS.alive("learner", "0"))
    member.put(KEYS.metrics("learner", "0"), encode(Metrics("learner", "0", time.time(), {"updates": 7})))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "risnoma.deploy.cli",
            "status",
            "--connect",
            router.endpoint,
            "--run",
            RUN,
            "--json",
            "--wait-s",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    assert doc["run"] == RUN
    assert [(m["role"], m["id"], m["alive"]) for m in doc["members"]] == [("learner", "0", True)]
    token.undeclare()
    bad = subprocess.run(
        [sys.executable, "-m", "risnoma.deploy.cli", "status", "--connect", router.endpoint, "--run", "bad/run"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and bad.stderr.startswith("risnoma status:")
