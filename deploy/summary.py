"""The end of a `risnoma up` run: `summary.json` and the readable summary printed after it."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any, TextIO

from rich.console import Console
from rich.table import Table

from risnoma.deploy.snapshot import RunSnapshot
from risnoma.deploy.versions import versions as package_versions

# Off a terminal (a log file, a pipe) rich would lay tables and lines out in 80 columns and cut the
# headers ("weigh…", "recei…"); this wide, each is printed whole (a table is as wide as its content).
LOG_WIDTH = 400


def output_console(file: TextIO | None = None) -> Console:
    """A console for a run's readable output: a terminal's own width, or off a terminal one wide
    enough that no table or line is cut or wrapped."""
    console = Console(file=file)
    return console if console.is_terminal else Console(file=file, width=LOG_WIDTH)


def _id_order(ident: str) -> tuple[int, str]:
    """Numeric ids in numeric order ("2" before "10")."""
    return len(ident), ident


def build_summary(
    snap: RunSnapshot, failed_start: bool = False, optimal: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Counters of every role, summed over restarts, and whether they add up; how every child
    stopped, and what (restarts, unclean stops) makes the run a failed one."""
    actors: dict[str, Any] = {}
    external: dict[str, Any] = {}
    unconfirmed: dict[str, int] = {}  # by actor: the batches its killed incarnations were putting
    for child in snap.by_role("actor"):
        docs = child.docs
        unconfirmed[child.ident] = sum(
            d["counters"].get("unconfirmed_transitions", 0) for d in docs if not d.get("final")
        )
        versions = sorted({v for d in docs for v in d["counters"].get("weights_versions", [])})
        actors[child.ident] = {
            "sent": sum(d["counters"].get("sent_transitions", 0) for d in docs),
            # acknowledged by the replay (on disk there); re-sent to a restarted replay (batches)
            "acknowledged": sum(d["counters"].get("acked_transitions", 0) for d in docs),
            "resent_batches": sum(d["counters"].get("resent_batches", 0) for d in docs),
            # held by a full outbox (the replay unreachable or slow to acknowledge): a stall, not a fault
            "outbox_waits": sum(d["counters"].get("outbox_waits", 0) for d in docs),
            "outbox_wait_s": round(sum(d["counters"].get("outbox_wait_s", 0.0) for d in docs), 3),
            "env_steps": sum(d["counters"].get("env_steps", 0) for d in docs),
            "episodes": sum(d["counters"].get("episodes", 0) for d in docs),
            "weights_versions": versions,
            "restarts": child.restarts,
            "endpoints_source": docs[-1]["counters"].get("endpoints_source") if docs else None,
        }
    replay, learner = snap.child("replay-0"), snap.child("learner-0")
    rc = replay.counters if replay else {}
    # What each replay incarnation rejected is its own (never logged, nothing to replay): summed over
    # restarts, as the actors' counters are. Its inserts and buffer are rebuilt from the log instead.
    replay_counters = [d.get("counters", {}) for d in replay.docs] if replay else []
    rejected_by_source: Counter[str] = Counter()
    for c in replay_counters:
        rejected_by_source.update(c.get("rejected_by_source", {}))
    accepted = rc.get("accepted_by_actor", {})
    duplicates = rc.get("duplicates_by_actor", {})
    for ident, a in actors.items():
        a["received"] = accepted.get(ident, 0)  # inserted into the buffer, each batch once
        # An incarnation killed while it was putting a batch counted that batch in its last status
        # (written just before the put); the replay's count says whether it got there.
        unsent = min(unconfirmed[ident], max(0, a["sent"] - a["received"]))
        if unsent:
            a["sent"] -= unsent
            a["killed_while_sending"] = unsent  # counted as sent by a killed incarnation, never stored
        a["duplicates_dropped"] = duplicates.get(ident, 0)  # batches
        # sent, acknowledged, and never inserted: must be 0 (eviction by capacity is not loss)
        a["lost"] = max(0, a["acknowledged"] - a["received"])
    # Actors `up` did not start (joined from elsewhere): what the replay received, what they last said.
    guests = {g.ident: g for g in snap.guests if g.role == "actor"}
    for ident in sorted(set(accepted) - set(actors), key=_id_order):
        metrics = guests[ident].metrics if ident in guests else {}
        external[ident] = {
            "received": accepted[ident],
            "sent_last_reported": metrics.get("sent_transitions"),
            "epsilon": metrics.get("epsilon"),
        }
    joined = sorted(set(actors) | set(external) | set(snap.joined.get("actor", ())), key=_id_order)
    lc = learner.counters if learner else {}
    eval_path = snap.out / "eval.json"
    evaluation = json.loads(eval_path.read_text()) if eval_path.exists() else None
    sent = sum(a["sent"] for a in actors.values())
    problems = list(snap.problems)
    problems += [
        f"actor-{ident} lost {a['lost']} acknowledged transitions (the replay never stored them)"
        for ident, a in actors.items()
        if a["lost"]
    ]
    if rc.get("disk_failures"):  # a full disk is survived, not hidden: the run is not OK
        state = f"still failing: {rc['disk_error']}" if rc.get("disk_error") else "recovered"
        problems.append(f"replay-0's log could not write ({rc['disk_failures']} failed writes, {state})")
    if failed_start:
        problems.insert(0, "the run did not start or was interrupted while starting")
    if optimal and "failed" in optimal:
        problems.append(f"no optimal pair: {optimal['failed']}")
    return {
        "ok": not problems,
        "problems": problems,
        "run": snap.run,
        "versions": package_versions(),
        "out": str(snap.out),
        "capture": str(snap.capture) if snap.capture else None,
        "actors": actors,
        # every actor that ever joined: those `up` started and those that came from elsewhere
        "actors_joined": joined,
        "external_actors": external,
        "transitions": {
            "sent": sent,
            "received": rc.get("inserts", 0),  # from every actor, external ones too
            "rejected_messages": sum(c.get("rejected", 0) for c in replay_counters),
            "rejected_by_source": dict(rejected_by_source),
            "stored": rc.get("size", 0),
            "sampled": rc.get("samples", 0),
            "adds_up": all(a["sent"] == a["received"] for a in actors.values()),  # up's own actors
            "acknowledged": sum(a["acknowledged"] for a in actors.values()),
            "lost": sum(a["lost"] for a in actors.values()),
            # by the buffer's capacity: not loss (the limiter's inserts survive restarts)
            "evicted": max(0, rc.get("limiter_inserts", 0) - rc.get("size", 0)),
            "backlog_at_stop": snap.backlog_at_stop,
        },
        # the budget's window: counters when every actor was producing and when the budget ended
        "budget": {
            "seconds": round(snap.budget_s, 2),
            "at_start": snap.at_budget_start,
            "at_end": snap.at_budget_end,
            "replay_queue_max": snap.replay_queue_max,
        },
        "learner": {
            "updates": lc.get("updates", 0),
            "weights_version": lc.get("weights_version", 0),
            "updates_per_s": lc.get("updates_per_s"),
            "loss": lc.get("loss"),
        },
        "restarts": {c.name: c.restarts for c in snap.children},
        "placement": {c.name: c.node or "local" for c in snap.children},
        # peak proportional set size of each local child (MB): what each role costs its host
        "pss_mb": dict(snap.pss_mb),
        # seconds from `up`'s start until every actor was producing
        "startup_s": round(snap.startup_s, 2),
        # every child's last exit: {"exit": code, "clean": bool, "why": text}
        "stops": {c.name: c.stop or {"exit": None, "clean": False, "why": "not stopped"} for c in snap.children},
        "final_evaluation": evaluation["mean"] if evaluation else None,
        "trajectory_figure": str(snap.out / "trajectory.png") if (snap.out / "trajectory.png").exists() else None,
        # Algorithm 2's last line: the best of the predictor's candidate sets under the learned policy
        "optimal_pair": optimal,
    }


def memory_line(pss_mb: dict[str, float]) -> str:
    """`memory (peak PSS, MB): router-0 62, ...; sum of peaks N` (what `up` and `actors` print)."""
    return (
        "memory (peak PSS, MB): "
        + ", ".join(f"{k} {v:.0f}" for k, v in pss_mb.items())
        + f"; sum of peaks {sum(pss_mb.values()):.0f}"
    )


def print_summary(summary: dict[str, Any], out: Path, console: Console | None = None) -> None:
    """The readable end of a run: the per-actor table, then a line per role and the verdict."""
    console = console or output_console()
    table = Table(title=f"run {summary['run']}: per actor")
    for col in ("actor", "sent", "acked", "received", "lost", "env steps", "episodes", "weights versions", "restarts"):
        table.add_column(col, justify="right")
    for ident, a in summary["actors"].items():
        v = a["weights_versions"]
        versions = f"{len(v)} ({v[0]}..{v[-1]})" if v else "0"
        table.add_row(
            ident,
            str(a["sent"]),
            str(a["acknowledged"]),
            str(a["received"]),
            str(a["lost"]),
            str(a["env_steps"]),
            str(a["episodes"]),
            versions,
            str(a["restarts"]),
        )
    for ident, a in summary.get("external_actors", {}).items():  # joined from elsewhere: the replay's count
        table.add_row(
            f"{ident} (joined)", str(a["sent_last_reported"] or "-"), "-", str(a["received"]), "-", "-", "-", "-", "-"
        )
    console.print(table)
    if len(summary.get("actors_joined", [])) > len(summary["actors"]):
        console.print(f"actors that joined the run: {', '.join(summary['actors_joined'])}")
    for ident, a in summary["actors"].items():
        if a.get("killed_while_sending"):
            console.print(
                f"actor {ident}: {a['killed_while_sending']} transitions it was putting when it was killed never "
                "reached the replay (not counted as sent)"
            )
    t = summary["transitions"]
    ok = "[green]add up[/green]" if t["adds_up"] else "[red]do NOT add up[/red]"
    console.print(
        f"transitions: sent {t['sent']}, received {t['received']} ({ok}), rejected messages "
        f"{t['rejected_messages']}, stored {t['stored']}, sampled {t['sampled']}; acknowledged "
        f"{t['acknowledged']}, lost {t['lost']}, evicted by capacity {t['evicted']}"
    )
    lr, b = summary["learner"], summary["budget"]
    console.print(f"learner: {lr['updates']} updates, weights version {lr['weights_version']}")
    if b["at_end"]:
        t_b = max(b["seconds"], 1e-9)
        console.print(
            f"budget window ({b['seconds']:.0f} s from when every actor was producing): "
            f"{(b['at_end']['updates'] - b['at_start']['updates']) / t_b:.1f} updates/s, "
            f"{(b['at_end']['received'] - b['at_start']['received']) / t_b:.0f} transitions/s into the "
            f"replay, replay queue at most {b['replay_queue_max']} messages"
        )
    ev = summary["final_evaluation"]
    if ev:
        console.print(
            f"final greedy evaluation: sum-rate {ev['sum_rate']:.2f} bit/s/Hz, return "
            f"{ev['episode_return']:.2f}, arrived {ev['arrived']:.0%}, steps {ev['steps']:.1f}"
        )
    if summary.get("startup_s"):
        console.print(f"started in {summary['startup_s']:.1f} s (until every actor was producing)")
    if summary.get("pss_mb"):
        console.print(memory_line(summary["pss_mb"]))
    restarts = {k: v for k, v in summary["restarts"].items() if v}
    if restarts:
        console.print(f"[red]restarts: {restarts}[/red]")
    if summary["trajectory_figure"]:
        console.print(f"trajectory figure: {summary['trajectory_figure']}")
    opt = summary.get("optimal_pair") or {}
    if "line" in opt:
        console.print(opt["line"], highlight=False)
        console.print(f"ranking of every candidate: {opt['file']}; the chosen trajectory: {opt['figure']}")
    elif opt:
        console.print(f"optimal pair: {opt.get('skipped') or opt.get('failed')}")
    if summary["ok"]:
        console.print("[green]run OK[/green]: no role restarted, every role stopped cleanly")
    else:
        console.print(f"[bold red]FAILED RUN[/bold red] ({len(summary['problems'])} problem(s)):")
        for problem in summary["problems"]:
            console.print(f"  [red]- {problem}[/red]", highlight=False)
    console.print(f"summary: {out / 'summary.json'}")
