"""`risnoma up`'s end-of-run summary off a terminal (a log file, a pipe): the per-actor table and
the lines after it are printed whole, not cut at rich's 80 columns."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import pytest
from rich.console import Console

from risnoma.deploy.summary import output_console, print_summary

HEADERS = ("actor", "sent", "acked", "received", "lost", "env steps", "episodes", "weights versions", "restarts")


def _summary(actors: int = 4) -> dict[str, Any]:
    """A summary as `build_summary` makes it, with numbers wide enough to need more than 80 columns."""
    actor = {
        "sent": 1_234_567,
        "acknowledged": 1_234_567,
        "received": 1_234_567,
        "lost": 0,
        "env_steps": 9_876_543,
        "episodes": 123_456,
        "weights_versions": list(range(1, 2001)),
        "restarts": 0,
    }
    sent = actors * actor["sent"]
    return {
        "ok": True,
        "problems": [],
        "run": "up-20261217-205313",
        "actors": {str(i): dict(actor) for i in range(actors)},
        "actors_joined": [str(i) for i in range(actors)],
        "external_actors": {"7": {"received": 4096, "sent_last_reported": 4096, "epsilon": 0.1}},
        "transitions": {
            "sent": sent,
            "received": sent,
            "rejected_messages": 0,
            "stored": 100_000,
            "sampled": 8_000_000,
            "adds_up": True,
            "acknowledged": sent,
            "lost": 0,
            "evicted": sent - 100_000,
        },
        "budget": {"seconds": 180.0, "at_start": {}, "at_end": {}, "replay_queue_max": 3},
        "learner": {"updates": 25_000, "weights_version": 2000},
        "restarts": {},
        "final_evaluation": {"sum_rate": 412.5, "episode_return": 88.1, "arrived": 1.0, "steps": 41.0},
        "startup_s": 10.4,
        "pss_mb": {"router-0": 62.0, "replay-0": 166.0, "learner-0": 183.0, "actor-0": 168.0},
        "trajectory_figure": None,
        "optimal_pair": None,
    }


def _render(console: Console, tmp_path: Path) -> str:
    print_summary(_summary(), tmp_path, console=console)
    return console.file.getvalue()  # type: ignore[attr-defined]


def test_off_a_terminal_no_header_or_cell_is_cut(tmp_path: Path) -> None:
    console = output_console(io.StringIO())
    assert not console.is_terminal
    text = _render(console, tmp_path)
    assert "…" not in text
    header = next(line for line in text.splitlines() if "weights versions" in line)
    assert all(h in header for h in HEADERS), header
    assert "2000 (1..2000)" in text  # the weights versions cell whole
    # each printed line is one line: the transitions line is not wrapped either
    assert any(line.startswith("transitions: sent") and "evicted by capacity" in line for line in text.splitlines())
    assert "run OK" in text


def test_rich_at_80_columns_would_cut_the_same_table(tmp_path: Path) -> None:
    """What the console above avoids: rich's default width off a terminal cuts the headers."""
    assert "…" in _render(Console(file=io.StringIO(), width=80), tmp_path)


def _child(name: str, docs: list[dict], restarts: int = 0, tmp: Path = Path("."), final: bool = False) -> Any:
    from risnoma.deploy.snapshot import ChildState

    role, _, ident = name.partition("-")
    return ChildState(
        name,
        role,
        ident,
        1,
        False,
        0,
        None,
        restarts,
        (),
        tmp / f"{name}.log",
        None,
        tuple({"counters": d, "final": final and k == len(docs) - 1} for k, d in enumerate(docs)),
    )


def _summary_of(tmp: Path, *children: Any) -> dict[str, Any]:
    """`build_summary` of a run snapshot holding `children` (made by `_child`)."""
    from risnoma.deploy.snapshot import RunSnapshot
    from risnoma.deploy.summary import build_summary

    snap = RunSnapshot(
        run="r", out=tmp, capture=None, budget="3 min", elapsed_s=1.0, children=children, events=(), problems=()
    )
    return build_summary(snap)


def test_an_actors_incarnations_are_summed_and_a_loss_is_a_problem(tmp_path: Path) -> None:
    """The summary sums each actor's status files over its restarts (sent, acknowledged, outbox
    stalls), takes what the replay stored from it, and names acknowledged transitions the replay
    never stored as a problem; duplicates dropped are counted, not lost."""
    actor = [
        {"sent_transitions": 100, "acked_transitions": 100, "outbox_waits": 1, "outbox_wait_s": 3.5},
        {"sent_transitions": 50, "acked_transitions": 40, "outbox_waits": 2, "outbox_wait_s": 1.0},
    ]
    replay = [{"inserts": 130, "accepted_by_actor": {"0": 130}, "duplicates_by_actor": {"0": 2}}]
    summary = _summary_of(
        tmp_path, _child("actor-0", actor, restarts=1, tmp=tmp_path), _child("replay-0", replay, tmp=tmp_path)
    )
    a = summary["actors"]["0"]
    assert (a["sent"], a["acknowledged"], a["received"], a["lost"]) == (150, 140, 130, 10)
    assert (a["outbox_waits"], a["outbox_wait_s"], a["duplicates_dropped"], a["restarts"]) == (3, 4.5, 2, 1)
    assert not summary["ok"] and summary["problems"] == [
        "actor-0 lost 10 acknowledged transitions (the replay never stored them)"
    ]
    assert summary["transitions"]["lost"] == 10 and not summary["transitions"]["adds_up"]


@pytest.mark.parametrize(("stored_of_the_killed", "sent", "killed_while_sending"), [(64, 114, 64), (128, 178, None)])
def test_a_batch_a_killed_actor_was_putting_counts_as_sent_only_if_the_replay_stored_it(
    tmp_path: Path, stored_of_the_killed: int, sent: int, killed_while_sending: int | None
) -> None:
    """An actor writes its status before each put, the batch counted and marked unconfirmed: an
    incarnation SIGKILLed between the two leaves 128 sent, 64 of them unconfirmed. The replay's
    count settles it: stored, it was sent; not stored, it never was (and the run still adds up)."""
    actor = [
        {"sent_transitions": 128, "acked_transitions": 64, "unconfirmed_transitions": 64},  # killed
        {"sent_transitions": 50, "acked_transitions": 50, "unconfirmed_transitions": 0},  # stopped
    ]
    stored = stored_of_the_killed + 50
    replay = [{"inserts": stored, "accepted_by_actor": {"0": stored}}]
    summary = _summary_of(
        tmp_path,
        _child("actor-0", actor, restarts=1, tmp=tmp_path, final=True),
        _child("replay-0", replay, tmp=tmp_path),
    )
    a = summary["actors"]["0"]
    assert (a["sent"], a["received"], a["lost"], a.get("killed_while_sending")) == (
        sent,
        stored,
        0,
        killed_while_sending,
    )
    assert summary["transitions"]["adds_up"] and summary["transitions"]["sent"] == sent
    said = io.StringIO()
    print_summary(summary, tmp_path, console=Console(file=said, width=200))
    assert ("64 transitions it was putting when it was killed never reached the replay" in said.getvalue()) == bool(
        killed_while_sending
    )


def test_an_unconfirmed_batch_does_not_hide_more_than_itself(tmp_path: Path) -> None:
    """Only the batch being put can be settled that way: a stopped incarnation's count stands, and a
    shortfall beyond the unconfirmed batch still does not add up."""
    actor = [{"sent_transitions": 192, "acked_transitions": 64, "unconfirmed_transitions": 64}]
    replay = [{"inserts": 64, "accepted_by_actor": {"0": 64}}]
    for final, sent in ((False, 128), (True, 192)):
        summary = _summary_of(
            tmp_path, _child("actor-0", actor, tmp=tmp_path, final=final), _child("replay-0", replay, tmp=tmp_path)
        )
        assert summary["actors"]["0"]["sent"] == sent and not summary["transitions"]["adds_up"], final


def test_what_each_replay_incarnation_rejected_is_summed_and_its_buffer_is_the_newest(tmp_path: Path) -> None:
    """A restarted replay rebuilds its buffer and inserts from its log, but what it rejected (never
    logged) is each incarnation's own: the summary sums the rejections over restarts and takes
    the stored and received counts from the newest incarnation alone."""
    replay = [
        {"inserts": 500, "size": 500, "rejected": 2, "rejected_by_source": {"risnoma/r/transitions/x": 2}},
        {
            "inserts": 900,  # the 500 replayed from the log, and 400 since
            "size": 900,
            "rejected": 3,
            "rejected_by_source": {"risnoma/r/transitions/x": 1, "risnoma/r/replay/demand/y": 2},
        },
    ]
    t = _summary_of(tmp_path, _child("replay-0", replay, restarts=1, tmp=tmp_path))["transitions"]
    assert t["rejected_messages"] == 5
    assert t["rejected_by_source"] == {"risnoma/r/transitions/x": 3, "risnoma/r/replay/demand/y": 2}
    assert (t["received"], t["stored"]) == (900, 900)
