"""The replay's write-ahead log, its record of what each actor's stream holds, and the actor's
outbox: the parts of at-least-once delivery that need no bus."""

from __future__ import annotations

import os

from hypothesis import given, settings
from hypothesis import strategies as st

from risnoma.actors.actor_core import Outbox
from risnoma.replay.held import MAX_RANGES, HeldSeqs
from risnoma.replay.log import DurableLog


def test_records_come_back_in_order_across_segments_and_restarts(tmp_path) -> None:
    log = DurableLog(tmp_path, segment_bytes=100)
    records = [bytes([i]) * (i * 7 % 40 + 1) for i in range(30)]
    for r in records:
        log.append(r)
    log.sync()
    assert len(log.indices()) > 3 and list(log.read()) == records
    log.close()
    again = DurableLog(tmp_path, segment_bytes=100)  # a restart appends to a new segment, never a cut one
    assert again.index > max(i for i in again.indices() if i < again.index)
    assert list(again.read()) == records


def test_a_torn_tail_ends_its_segment_and_what_came_before_survives(tmp_path) -> None:
    log = DurableLog(tmp_path)
    for i in range(5):
        log.append(b"record %d" % i)
    log.close()
    seg = tmp_path / "00000000.seg"
    size = seg.stat().st_size
    os.truncate(seg, size - 3)  # a crash in the middle of the last record
    again = DurableLog(tmp_path)
    assert list(again.read()) == [b"record %d" % i for i in range(4)] and again.torn == 1
    with open(seg, "r+b") as f:  # a flipped byte inside the second record: its CRC no longer matches
        f.seek(8 + 8 + 8 + 3)
        f.write(b"X")
    third = DurableLog(tmp_path)
    assert list(third.read()) == [b"record 0"] and third.torn == 1


def test_a_checkpoint_rolls_the_log_and_drops_what_it_holds(tmp_path) -> None:
    log = DurableLog(tmp_path)
    log.append(b"before")
    start = log.roll()  # what a checkpoint stores: replay from here
    log.append(b"after")
    log.sync()
    assert log.drop_before(start) == 1
    assert list(log.read(start)) == [b"after"] and log.indices() == [start]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 60), max_size=200))
def test_held_seqs_count_each_seq_once_whatever_the_order(seqs) -> None:
    held = HeldSeqs()
    new = [held.add("a", s) for s in seqs]
    assert sum(new) == len(set(seqs))  # a re-sent seq is a duplicate, a new one never is
    assert all(("a", s) in held for s in seqs) and ("a", 61) not in held and ("b", seqs[0] if seqs else 0) not in held
    rs = held.ranges.get("a", [])
    assert all(lo <= hi for lo, hi in rs) and all(rs[i][1] + 1 < rs[i + 1][0] for i in range(len(rs) - 1))
    restored = HeldSeqs()
    restored.load(held.state())
    assert restored.ranges == held.ranges


def test_scattered_seqs_stay_bounded() -> None:
    held = HeldSeqs()
    for s in range(0, 4 * MAX_RANGES * 2, 2):  # every other seq: no two ranges ever merge on their own
        held.add("a", s)
    assert len(held.ranges["a"]) <= MAX_RANGES


def test_the_outbox_forgets_what_acks_cover_and_keeps_order() -> None:
    box = Outbox(4)
    for seq in range(100, 104):
        box.add(seq, 8, b"%d" % seq)
    assert box.full
    assert box.ack([[100, 101], [103, 200]]) == (3, 24)
    assert [s for s, _, _ in box.pending()] == [102] and not box.full


def test_the_outbox_hands_back_what_waited_too_long_once_per_interval() -> None:
    box = Outbox(8)
    box.add(1, 8, b"a", now=0.0)
    box.add(2, 8, b"b", now=4.0)
    assert [s for s, _, _ in box.stale(now=6.0, older_than_s=5.0)] == [1]  # sent at 0: due again
    assert box.stale(now=7.0, older_than_s=5.0) == []  # 1 was just sent again; 2 is 3 s old
    box.ack([[1, 1]])
    assert [s for s, _, _ in box.stale(now=20.0, older_than_s=5.0)] == [2]
