"""`risnoma actors --count N ...`: the actors of one host, forked from one fork server, watched.

On a host that only runs actors (the scale-out of README "Several hosts"), one command instead of N
`risnoma actor` processes of ~540 MB each: the actors are forked from a fork server that imported
torch and the actor's modules once (`deploy.forkserver`), so each costs the host ~170 MB
(`bench/role_memory.py`). Every flag it does not know goes to each actor unchanged; each actor
takes a free id on the bus. A crashed actor is restarted with back-off; SIGINT/SIGTERM stops them
all cleanly; a line of progress every --every-s; at the end a line per actor and its peak PSS.
Exit status 1 when an actor was restarted or did not stop cleanly (a failed run), else 0.

    risnoma actors --count 4 --config hosts.toml --envs 64
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from risnoma.bus.role.core import Every
from risnoma.bus.role.process import STOP_DEADLINE_S, STOP_GRACE_S, setup_process
from risnoma.deploy.forkserver import ForkServer
from risnoma.deploy.summary import memory_line
from risnoma.deploy.supervisor import Child, Supervisor


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="risnoma actors",
        description="The actors of one host, forked from one fork server, watched and "
        "restarted; a line per actor and its memory at the end.",
        epilog="Any other flag is an actor's (risnoma actor --help), given to each actor.",
    )
    p.add_argument("--count", type=int, default=2, help="actors on this host (default 2)")
    p.add_argument(
        "--logs",
        type=Path,
        default=None,
        help="folder of the actors' logs and status files (default runs/actors-<date>-<time>)",
    )
    p.add_argument("--every-s", type=float, default=10.0, help="seconds between progress lines (default 10)")
    p.add_argument("--no-fork", action="store_true", help="each actor its own interpreter (no fork server)")
    return p


def main(argv: list[str]) -> int:
    args, actor_argv = _parser().parse_known_args(argv)
    if args.count < 1:
        print("risnoma actors: --count must be at least 1", file=sys.stderr)
        return 2
    taken = [flag for flag in ("--id", "--status-file") for a in actor_argv if a == flag or a.startswith(flag + "=")]
    if taken:
        print(
            f"risnoma actors: {', '.join(dict.fromkeys(taken))} is set per actor by this command (each takes a "
            "free id; status files go under --logs)",
            file=sys.stderr,
        )
        return 2
    stop = setup_process("actors", "0", threads=0)
    logging.getLogger().setLevel(logging.WARNING)
    logging.getLogger("risnoma.up").setLevel(logging.ERROR)  # the supervisor's events are printed below, a line each
    logs = args.logs or Path("runs") / time.strftime("actors-%Y%m%d-%H%M%S")
    status_dir = logs / "status"
    forks = None
    if not args.no_fork:
        forks = ForkServer()
        forks.start(["risnoma.actors.actor"], title=f"risnoma fork-server (actors, logs {logs})")
    sup = Supervisor(status_dir)
    peak: dict[str, float] = {}
    started = time.monotonic()
    try:
        for i in range(args.count):
            sup.add(Child("actor", str(i), list(actor_argv), logs, forks=forks))
        print(f"{args.count} actors started (logs in {logs}); Ctrl-C stops them", flush=True)
        progress, memory = Every(args.every_s), Every(5.0, now=0.0)
        told = 0
        while not stop.is_set():
            sup.poll()
            for event in sup.events[told:]:  # a crash (with its error and log) and each restart
                print(event, flush=True)
            told = len(sup.events)
            if memory.due():
                sup.sample_memory(peak, forks)
            running = [c for c in sup.children if c.alive()]
            if not running and all(c.proc is not None and c.proc.poll() == 0 for c in sup.children):
                break  # every actor finished its work (--max-steps)
            if progress.due():
                sent = sum(
                    d.get("counters", {}).get("sent_transitions", 0)
                    for c in sup.children
                    for d in c.statuses(status_dir)
                )
                print(
                    f"{time.monotonic() - started:6.0f} s: {len(running)}/{args.count} actors running, "
                    f"{sent} transitions sent, {sum(c.restarts for c in sup.children)} restarts",
                    flush=True,
                )
            stop.wait(0.5)
    finally:
        sup.stop(["actor"], timeout_s=STOP_DEADLINE_S["actor"] + STOP_GRACE_S)
        if forks is not None:
            forks.close()
    rows = []
    for c in sup.children:
        docs = c.statuses(status_dir)
        rows.append(
            {
                "actor": c.name,
                "ids": [d.get("id") for d in docs],
                "restarts": c.restarts,
                "sent": sum(d.get("counters", {}).get("sent_transitions", 0) for d in docs),
                "acknowledged": sum(d.get("counters", {}).get("acked_transitions", 0) for d in docs),
                "stop": c.stop_record,
                "pss_mb": round(peak.get(c.name, 0.0), 1),
            }
        )
    problems = sup.problems()
    summary = {
        "ok": not problems,
        "problems": problems,
        "actors": rows,
        "pss_mb": {k: round(v, 1) for k, v in peak.items()},
    }
    (logs / "summary.json").write_text(json.dumps(summary, indent=1))
    for r in rows:
        print(
            f"{r['actor']}: bus id {'/'.join(map(str, r['ids'])) or '-'}, sent {r['sent']}, acknowledged "
            f"{r['acknowledged']}, restarts {r['restarts']}, {r['stop']['why'] if r['stop'] else 'not stopped'}"
        )
    if peak:
        print(memory_line(peak))
    if problems:
        print(f"FAILED ({len(problems)} problem(s)):\n" + "\n".join(f"  - {p}" for p in problems))
    else:
        print("OK: no actor restarted, every actor stopped cleanly")
    print(f"summary: {logs / 'summary.json'}")
    return 0 if not problems else 1
