"""Faults at random over a long run: does the system recover from each, and does it lose anything?

    python bench/chaos.py [--minutes 60] [--seed 0] [--keep-out DIR]     (--minutes 5: a quick look)

Starts `risnoma up --actors 2` (router, replay, learner, predictor, recorder with capture on, two
actors) on the small test configuration, plus one actor on a second "host": a network namespace
joined to this one by a veth pair, reaching the router at its end of the link (root and
`ip netns` needed; without them the partition fault is left out). Then, every 30-120 s (seeded;
from one fault's start to the next, never before the last one is recovered from or given up on),
one fault, its kind from shuffled rounds (each kind once per round, so an hour meets every kind
about as often as the others):

  kill       SIGKILL of a random role (router, replay, learner, an actor, recorder, predictor)
  hang       SIGSTOP of a random role for 10-30 s, then SIGCONT (a hung process)
  partition  the second host's link down for 30 s, then up again
  burst      10,000 hostile messages from a stranger on a transitions key

Recovery is what must follow each: a killed role running again (a new incarnation making progress:
the replay storing, the learner updating, the actor sending, a new router with acknowledgements
flowing, a new recorder or predictor process) and the learner updating again; after a hang or a
partition, the learner updating and every actor's transitions acknowledged again; after a burst,
every one of the stranger's messages that Zenoh delivered (a witness client counts them) counted
by the replay as rejected or dropped, and the learner updating. A fault not recovered from
within 120 s is "unrecovered". At the end it stops `up` with Ctrl-C and prints, per fault kind:
injected, recovered, seconds to recover (median, max); per actor sent / acknowledged / stored /
lost; the learner's updates before and after each fault; peak memory per role; and whether each
capture part's summary loads (mcap's seeking reader). Last line:
`chaos: F faults, lost L, unrecovered U` (goal: lost 0, unrecovered 0). Exit 0 when both are 0.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _harness import DeliveryWitness, stop_on_signals

from risnoma.bus.role.options import read_status
from risnoma.bus.testing import free_port, plain_zenoh_config, small_system_config
from risnoma.deploy.up_config import up_command

ROLES = ("router-0", "replay-0", "learner-0", "actor-0", "actor-1", "recorder-0", "predictor-0")
KINDS = ("kill", "hang", "partition", "burst")
RECOVERY_S = 120.0
HOST_IP, GUEST_IP = "10.233.0.1", "10.233.0.2"


def newest(status: Path) -> dict[str, tuple[int, dict]]:
    """role-id -> (incarnation, counters) of its newest status file (incarnations sorted as numbers)."""
    out: dict[str, tuple[int, dict]] = {}
    for path in status.glob("*.json"):
        name, _, inc = path.name.removesuffix(".json").rpartition(".")
        if not inc.isdigit():
            continue
        doc = read_status(path) or {}
        if name not in out or int(inc) > out[name][0]:
            out[name] = (int(inc), {**doc.get("counters", {}), "pid": doc.get("pid")})
    return out


def total(status: Path, name: str, key: str) -> int:
    """`key` summed over every incarnation of `name` (a restarted actor counts from 0 again)."""
    return sum(
        int((read_status(path) or {}).get("counters", {}).get(key, 0) or 0) for path in status.glob(f"{name}.*.json")
    )


def counter(status: Path, name: str, key: str) -> int:
    return int(newest(status).get(name, (0, {}))[1].get(key, 0) or 0)


def pids_with(text: str) -> list[int]:
    """Processes whose command line holds `text`."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                if text.encode() in (entry / "cmdline").read_bytes().replace(b"\0", b" "):
                    found.append(int(entry.name))
            except OSError:
                pass
    return found


def _words(pid: int) -> list[bytes]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").split()
    except OSError:
        return []


class Guest:
    """The second host: a network namespace and the veth pair to it (None where not allowed)."""

    def __init__(self) -> None:
        self.ns, self.link = f"rn-chaos-{os.getpid()}", f"vc{os.getpid() % 10000}"
        self.ok = False
        if shutil.which("ip") is None or os.geteuid() != 0:
            return
        steps = [
            ("netns", "add", self.ns),
            ("link", "add", self.link, "type", "veth", "peer", "name", f"{self.link}g"),
            ("link", "set", f"{self.link}g", "netns", self.ns),
            ("addr", "add", f"{HOST_IP}/24", "dev", self.link),
            ("-n", self.ns, "addr", "add", f"{GUEST_IP}/24", "dev", f"{self.link}g"),
            ("link", "set", self.link, "up"),
            ("-n", self.ns, "link", "set", f"{self.link}g", "up"),
            ("-n", self.ns, "link", "set", "lo", "up"),
        ]
        for step in steps:
            if subprocess.run(["ip", *step], capture_output=True).returncode != 0:
                self.close()
                return
        self.ok = True

    def set_link(self, up: bool) -> None:
        """The second host's end of the link down or up (this host keeps its address)."""
        subprocess.run(["ip", "-n", self.ns, "link", "set", f"{self.link}g", "up" if up else "down"], check=True)

    def close(self) -> None:
        subprocess.run(["ip", "link", "del", self.link], capture_output=True)
        subprocess.run(["ip", "netns", "del", self.ns], capture_output=True)


class Chaos:
    def __init__(self, out: Path, run: str, port: int, endpoint: str, guest: Guest) -> None:
        self.out, self.run, self.port, self.endpoint, self.guest = out, run, port, endpoint, guest
        self.status = out / run / "status"
        self.guest_status = out / "guest-actor.json"
        self.stopped: list[int] = []  # pids held by SIGSTOP (SIGCONT at the end in any case)
        self.delivered = 0  # hostile messages of the bursts that Zenoh delivered (the witness's count)

    # ---- where each role is -----------------------------------------------------------------
    def pid(self, role: str) -> int | None:
        if role == "router-0":
            found = pids_with(f"--listen {self.endpoint}")
        elif role in ("recorder-0", "predictor-0"):  # they keep no status file: by their command line
            word = b"record" if role == "recorder-0" else b"predictor"
            found = [p for p in pids_with(self.run) if word in _words(p)[2:4]]
        else:
            found = [newest(self.status).get(role, (0, {}))[1].get("pid")]
        live = [p for p in found if p and Path(f"/proc/{p}").exists()]
        return live[0] if live else None

    def updates(self) -> int:
        return counter(self.status, "learner-0", "updates")

    def acked(self) -> dict[str, int]:
        got = {a: total(self.status, a, "acked_transitions") for a in ("actor-0", "actor-1")}
        if self.guest.ok and self.guest_status.exists():
            got["guest"] = int((read_status(self.guest_status) or {}).get("counters", {}).get("acked_transitions", 0))
        return got

    def wait(self, cond, timeout: float = RECOVERY_S) -> float | None:  # type: ignore[no-untyped-def]
        """Seconds until `cond()` held (polled), None if it did not within `timeout`."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            try:
                if cond():
                    return time.monotonic() - t0
            except (OSError, ValueError, IndexError):
                pass
            time.sleep(0.5)
        return None

    def learning_and_acking(self, updates: int, acked: dict[str, int]) -> bool:
        now = self.acked()
        return self.updates() >= updates + 20 and all(now.get(a, 0) > n for a, n in acked.items())

    # ---- the faults --------------------------------------------------------------------------
    def kill(self, rng: random.Random) -> tuple[str, float | None]:
        role = rng.choice(ROLES)
        pid = self.pid(role)
        if pid is None:
            return f"kill {role} (not running)", None
        inc = newest(self.status).get(role, (0, {}))[0]
        updates, acked = self.updates(), self.acked()
        os.kill(pid, signal.SIGKILL)

        def back() -> bool:
            new = self.pid(role)
            if new is None or new == pid:
                return False
            if role in ("replay-0", "learner-0", "actor-0", "actor-1"):
                key = {"replay-0": "inserts", "learner-0": "updates"}.get(role, "sent_batches")
                inc_now, counters = newest(self.status).get(role, (0, {}))
                if inc_now <= inc or not counters.get(key):
                    return False
            return self.updates() >= updates + 20 and self.learning_and_acking(updates, acked)

        return f"kill {role}", self.wait(back)

    def hang(self, rng: random.Random) -> tuple[str, float | None]:
        role, seconds = rng.choice(ROLES), rng.uniform(10, 30)
        pid = self.pid(role)
        if pid is None:
            return f"hang {role} (not running)", None
        os.kill(pid, signal.SIGSTOP)
        self.stopped.append(pid)
        time.sleep(seconds)
        updates, acked = self.updates(), self.acked()
        os.kill(pid, signal.SIGCONT)
        self.stopped.remove(pid)
        return f"hang {role} {seconds:.0f} s", self.wait(lambda: self.learning_and_acking(updates, acked))

    def partition(self, rng: random.Random) -> tuple[str, float | None]:
        self.guest.set_link(False)
        try:
            time.sleep(30)
        finally:
            self.guest.set_link(True)
        updates, acked = self.updates(), self.acked()
        return "partition 30 s", self.wait(lambda: self.learning_and_acking(updates, acked))

    def burst(self, rng: random.Random) -> tuple[str, float | None]:
        """10,000 hostile messages from a plain client. A second plain client (the witness) counts
        what the router delivers of them: `put` returns once a message is queued in the sender,
        and a session closed with messages still queued discards them (bench/fuzz.py found it),
        so the sender waits for the witness before it closes, and recovery is measured against
        what was delivered: every one of them rejected, or dropped by the full inbox, and counted."""
        import zenoh

        key = f"risnoma/{self.run}/transitions/stranger"
        before = newest(self.status).get("replay-0", (0, {}))
        updates = self.updates()
        junk = [bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 512))) for _ in range(64)]
        tag = b"risnoma-chaos"
        with DeliveryWitness(self.endpoint, [key], tag) as watcher, zenoh.open(plain_zenoh_config(self.endpoint)) as s:
            pub = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            for i in range(10_000):
                pub.put(junk[i % len(junk)], attachment=tag)
            delivered = watcher.wait(key, 10_000, 60)
            pub.undeclare()
        self.delivered += delivered

        def absorbed() -> bool:
            incarnation, replay = newest(self.status).get("replay-0", (0, {}))
            base = before[1] if incarnation == before[0] else {}  # a restarted replay counts afresh

            def count(status: dict) -> int:
                rejected = int(status.get("rejected_by_source", {}).get(key, 0))
                return rejected + int(status.get("inbox_dropped_by_kind", {}).get("transitions", 0))

            return count(replay) - count(base) >= delivered and self.updates() >= updates + 20

        return "burst 10,000", self.wait(absorbed)


def capture_parts_load(capture: Path) -> dict[str, bool]:
    from mcap.reader import make_reader

    sound = {}
    for part in sorted(capture.parent.glob(capture.stem + "*.mcap")):
        try:
            with open(part, "rb") as f:
                sound[part.name] = make_reader(f).get_summary() is not None
        except Exception:  # noqa: BLE001  (a cut file: its summary does not load)
            sound[part.name] = False
    return sound


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=60.0, help="how long faults are injected (default 60)")
    p.add_argument("--seed", type=int, default=0, help="seeds the faults' order, kinds and intervals")
    p.add_argument("--keep-out", type=Path, default=None, help="keep the run folder here")
    args = p.parse_args()
    stop_on_signals()
    rng = random.Random(args.seed)
    out = args.keep_out or Path(tempfile.mkdtemp(prefix="risnoma-chaos-"))
    out.mkdir(parents=True, exist_ok=True)
    (out / "chaos.toml").write_text(small_system_config(connect_timeout_s=120.0))
    guest = Guest()
    run, port = f"chaos{os.getpid()}", free_port()
    host = HOST_IP if guest.ok else "127.0.0.1"
    endpoint = f"tcp/{host}:{port}"
    capture = out / "chaos.mcap"
    flags = ["--actors", "2", "--minutes", str(args.minutes + 10), "--no-view", "--capture", str(capture)]
    flags += ["--capture-exclude", "replay/batches/**", "--predictor-flags=--n 20 --p 1 --d 0 --q 0 --epochs 10"]
    flags += ["--router-host", host]
    up = subprocess.Popen(
        up_command(out / "chaos.toml", run, out / run, *flags, port=port),
        stdout=open(out / "up.log", "w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    chaos = Chaos(out, run, port, endpoint, guest)
    guest_actor: subprocess.Popen | None = None
    faults: list[dict[str, Any]] = []
    try:
        if chaos.wait(lambda: chaos.updates() > 50, timeout=300) is None:
            raise SystemExit(f"the system did not start training; see {out / 'up.log'}")
        if guest.ok:
            guest_actor = subprocess.Popen(
                ["ip", "netns", "exec", guest.ns, sys.executable, "-m", "risnoma.deploy.cli", "actor"]
                + ["--config", str(out / "chaos.toml"), "--connect", endpoint, "--run", run, "--no-shared-memory"]
                + ["--status-file", str(chaos.guest_status), "--connect-timeout-s", "120"],
                stdout=open(out / "guest-actor.log", "w"),
                stderr=subprocess.STDOUT,
            )
            chaos.wait(lambda: chaos.acked().get("guest", 0) > 0, timeout=180)
        kinds = [k for k in KINDS if guest.ok or k != "partition"]
        print(f"chaos: {args.minutes:g} min of faults ({', '.join(kinds)}) on run {run}; folder {out}", flush=True)
        end = time.monotonic() + args.minutes * 60
        next_at, round_left = time.monotonic() + rng.uniform(30, 120), []
        while True:
            time.sleep(max(0.0, min(next_at, end) - time.monotonic()))
            if time.monotonic() >= end:
                break
            if not round_left:
                round_left = rng.sample(kinds, len(kinds))
            kind = round_left.pop()
            next_at = time.monotonic() + rng.uniform(30, 120)
            before = chaos.updates()
            what, took = getattr(chaos, kind)(rng)
            faults.append({"kind": kind, "what": what, "recover_s": took, "updates_before": before})
            faults[-1]["updates_after"] = chaos.updates()
            shown = f"{took:.1f} s" if took is not None else "NOT RECOVERED"
            print(
                f"  {len(faults):3d} {what:<28} recovered in {shown}; updates {before} -> {chaos.updates()}", flush=True
            )
    finally:
        for pid in chaos.stopped:
            os.kill(pid, signal.SIGCONT)
        if guest_actor is not None:
            guest_actor.send_signal(signal.SIGINT)
            try:
                guest_actor.wait(90)
            except subprocess.TimeoutExpired:
                guest_actor.kill()
        if up.poll() is None:
            up.send_signal(signal.SIGINT)
        try:
            up.wait(300)
        except subprocess.TimeoutExpired:
            os.killpg(up.pid, signal.SIGKILL)
        try:
            os.killpg(up.pid, signal.SIGKILL)  # whatever of its group is left
        except ProcessLookupError:
            pass
        guest.close()
    summary = json.loads((out / run / "summary.json").read_text())
    print(f"\n{'fault':>10} {'injected':>9} {'recovered':>10} {'median s':>9} {'max s':>7}")
    for kind in KINDS:
        mine = [f for f in faults if f["kind"] == kind]
        times = [f["recover_s"] for f in mine if f["recover_s"] is not None]
        med = f"{statistics.median(times):.1f}" if times else "-"
        top = f"{max(times):.1f}" if times else "-"
        print(f"{kind:>10} {len(mine):>9} {len(times):>10} {med:>9} {top:>7}")
    lost = summary["transitions"]["lost"]
    bursts = sum(f["kind"] == "burst" for f in faults)
    print(f"bursts: {bursts * 10_000:,} hostile messages sent, {chaos.delivered:,} delivered (the witness)")
    print(f"\n{'actor':>7} {'sent':>9} {'acked':>9} {'stored':>9} {'lost':>6} {'restarts':>8}")
    for ident, a in summary["actors"].items():
        print(f"{ident:>7} {a['sent']:>9} {a['acknowledged']:>9} {a['received']:>9} {a['lost']:>6} {a['restarts']:>8}")
    if guest.ok and chaos.guest_status.exists():
        g = (read_status(chaos.guest_status) or {}).get("counters", {})
        stored = sum(e["received"] for e in summary["external_actors"].values())
        guest_lost = max(0, int(g.get("acked_transitions", 0)) - stored)
        lost += guest_lost
        print(
            f"{'guest':>7} {g.get('sent_transitions', 0):>9} {g.get('acked_transitions', 0):>9} {stored:>9} {guest_lost:>6}"
        )
    print("\npeak memory (PSS, MB): " + ", ".join(f"{k} {v:.0f}" for k, v in summary.get("pss_mb", {}).items()))
    parts = capture_parts_load(capture)
    print(f"capture parts whose summary loads: {sum(parts.values())} of {len(parts)} {parts}")
    print(f"restarts by role: {summary['restarts']}; `up` exit {up.returncode} (restarts make it a failed run)")
    (out / "chaos.json").write_text(json.dumps({"faults": faults, "summary": summary, "capture": parts}, indent=1))
    unrecovered = sum(1 for f in faults if f["recover_s"] is None)
    print(f"chaos: {len(faults)} faults, lost {lost}, unrecovered {unrecovered}")
    return 0 if lost == 0 and unrecovered == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
