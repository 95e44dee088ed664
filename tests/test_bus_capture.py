"""Capture: record a known stream, read it back byte-identical; a killed recorder; inspect; play."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from risnoma.bus.capture.reading import Capture
from risnoma.bus.capture.record import Recorder
from risnoma.bus.cli import inspect_main
from risnoma.bus.net.keys import Keys, kind_of_key, qos
from risnoma.bus.net.session import BusConfig, open_session
from risnoma.bus.testing import free_port, sample_messages, stop_process, transition_batch
from risnoma.bus.wire.codec import encode
from risnoma.bus.wire.messages import Demand, Metrics

pytestmark = pytest.mark.xdist_group("processes")  # starts processes: all such tests share one worker

CLI = [sys.executable, "-m", "risnoma.deploy.cli"]
KIND_KEY = {
    "risnoma.TransitionBatch": "transitions",
    "risnoma.SampleBatch": "batches",
    "risnoma.PriorityUpdate": "priorities",
    "risnoma.Weights": "weights",
    "risnoma.Demand": "demand",
    "risnoma.Endpoints": "endpoints",
    "risnoma.Metrics": "metrics",
    "risnoma.Ack": "acks",
}


def _key(keys: Keys, schema: str, i: int = 0) -> str:
    return {
        "transitions": keys.transitions(f"a{i % 2}"),
        "batches": keys.batches("l0"),
        "priorities": keys.priorities(),
        "weights": keys.weights(),
        "demand": keys.demand("l0"),
        "endpoints": keys.endpoints(),
        "metrics": keys.metrics("actor", str(i % 2)),
        "acks": keys.acks(),
    }[KIND_KEY[schema]]


def _stop(proc: subprocess.Popen[bytes]) -> None:
    stop_process(proc, timeout=10)


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    """A `risnoma router` subprocess on a free port."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(CLI + ["router", "--listen", ep], stderr=subprocess.DEVNULL)
    try:
        open_session(BusConfig(connect=[ep], connect_timeout_s=30)).close()
        yield ep
    finally:
        _stop(proc)


def _session(ep: str, run: str) -> zenoh.Session:
    return open_session(BusConfig(connect=[ep], connect_timeout_s=10, run=run))


def _wait(pred: object, timeout: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():  # type: ignore[operator]
            return True
        time.sleep(0.02)
    return False


def _publish(session: zenoh.Session, stream: list[tuple[str, bytes]]) -> None:
    pubs = {k: session.declare_publisher(k, **qos(kind_of_key(k) or "transitions")) for k in dict(stream)}
    assert _wait(lambda: all(p.matching_status.matching for p in pubs.values())), "recorder never subscribed"
    for key, data in stream:
        pubs[key].put(data)
    for p in pubs.values():
        p.undeclare()


def _stream(keys: Keys, rounds: int) -> list[tuple[str, bytes]]:
    out = []
    for i in range(rounds):
        for m in sample_messages():
            if isinstance(m, Metrics):
                m = Metrics("actor", str(i % 2), 1.7e9 + i, {"step": i, "loss": 0.5 / (i + 1)})
            out.append((_key(keys, m.SCHEMA, i), encode(m)))
    return out


@pytest.fixture
def recorded(endpoint: str, tmp_path: Path) -> tuple[str, Path, list[tuple[str, bytes]]]:
    keys = Keys("rt")
    path = tmp_path / "run.mcap"
    stream = _stream(keys, 12)
    with _session(endpoint, "rt") as rec_session, _session(endpoint, "rt") as pub_session:
        recorder = Recorder(rec_session, keys, path).start()
        try:
            _publish(pub_session, stream)
            assert _wait(lambda: recorder.written >= len(stream))
        finally:
            recorder.stop()
    return endpoint, path, stream


def test_round_trip_with_plain_mcap_reader(recorded: tuple[str, Path, list[tuple[str, bytes]]]) -> None:
    _, path, stream = recorded
    sent: dict[str, list[bytes]] = defaultdict(list)
    for key, data in stream:
        sent[key].append(data)
    got: dict[str, list[bytes]] = defaultdict(list)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == len(stream)
        assert len(summary.schemas) == 8 and len(summary.channels) == len(sent)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            got[channel.topic].append(message.data)
            assert schema is not None and schema.name == {
                "transitions": "risnoma.TransitionBatch",
                "metrics": "risnoma.Metrics",
            }.get(kind_of_key(channel.topic) or "", schema.name)
            assert message.publish_time > 0 and message.log_time >= message.publish_time - 10**9
            if schema.name == "risnoma.Metrics":
                assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
                assert json.loads(schema.data)["title"] == "risnoma.Metrics"
    assert got == sent  # byte-identical, on the right channel, in order


def test_inspect_summary_show_export(
    recorded: tuple[str, Path, list[tuple[str, bytes]]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, path, stream = recorded
    assert inspect_main([str(path)]) == 0
    text = capsys.readouterr().out
    assert "complete" in text and f"{len(stream)} messages" in text and "risnoma/rt/transitions/a0" in text
    assert inspect_main([str(path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["messages"] == len(stream) and summary["invalid"] == 0 and summary["complete"]
    assert inspect_main([str(path), "--topic", "risnoma/rt/transitions/*", "--show", "2"]) == 0
    shown = capsys.readouterr().out
    assert shown.count("--- risnoma/rt/transitions/") == 2 and "next.observation" in shown and "float32" in shown
    assert "[8, 23]" in shown and "mean" in shown
    assert inspect_main([str(path), "--topic", Keys("rt").demand("l0"), "--show", "1"]) == 0
    assert '"credits": 4' in capsys.readouterr().out
    out = tmp_path / "export"
    assert inspect_main([str(path), "--export", str(out)]) == 0
    csv_text = (out / "risnoma__rt__metrics__actor__0.csv").read_text().splitlines()
    assert csv_text[0].split(",")[:5] == ["log_time_ns", "publish_time_ns", "time", "role", "ident"]
    assert len(csv_text) == 1 + 6
    arrays = np.load(out / "risnoma__rt__transitions__a0.npz")
    assert arrays["observation"].shape == (6 * 8, 23) and arrays["action"].dtype == np.bool_
    assert (out / "risnoma__rt__weights__v12.npz").exists()
    # bad flags: one line naming what is wrong, exit 2
    assert inspect_main([str(path), "--topic", "risnoma//rt"]) == 2
    assert "is not a key expression" in capsys.readouterr().err
    assert inspect_main([str(path), "--obs-dim", "23"]) == 2
    assert "--obs-dim and --nvec go together" in capsys.readouterr().err


def test_inspect_counts_invalid_messages(endpoint: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    keys, path = Keys("bad"), tmp_path / "bad.mcap"
    with _session(endpoint, "bad") as rs, _session(endpoint, "bad") as ps:
        recorder = Recorder(rs, keys, path).start()
        _publish(ps, [(keys.demand("l0"), encode(Demand("l0", 1))), (keys.demand("l0"), b"garbage")])
        assert _wait(lambda: recorder.written >= 2)
        recorder.stop()
    assert inspect_main([str(path)]) == 1  # scripts can rely on it
    captured = capsys.readouterr()
    assert "invalid: 1" in captured.out and "neither safetensors nor JSON" in captured.out
    assert "1 message(s) fail validation" in captured.err
    (tmp_path / "not.mcap").write_bytes(b"hello, not a capture")
    assert inspect_main([str(tmp_path / "not.mcap")]) == 2
    assert "is not an MCAP file" in capsys.readouterr().err


def test_killed_recorder_leaves_readable_prefix_then_play(
    endpoint: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    keys, path = Keys("kill"), tmp_path / "killed.mcap"
    stream = [(keys.transitions(f"a{i % 2}"), encode(transition_batch(8, seed=i, seq=i))) for i in range(300)]
    rec = subprocess.Popen(
        CLI + ["record", "--connect", endpoint, "--run", "kill", "--out", str(path), "--chunk-kib", "16"],
        stderr=subprocess.DEVNULL,
    )
    try:
        with _session(endpoint, "kill") as ps:
            _publish(ps, stream)
            assert _wait(lambda: path.exists() and path.stat().st_size > 200_000)
        time.sleep(0.5)
        rec.send_signal(signal.SIGKILL)
        rec.wait(timeout=10)
    finally:
        _stop(rec)
    capture = Capture(path)
    prefix = [(r.topic, r.data) for r in capture.records()]
    assert capture.truncated and len(prefix) >= 100
    assert prefix == stream[: len(prefix)]
    assert inspect_main([str(path)]) == 1  # what was readable is summarised, and the status says it is cut
    captured = capsys.readouterr()
    assert "CUT SHORT" in captured.out and "is not a finished MCAP file" in captured.err

    # play --fast into a fresh subscriber delivers every message of the capture
    with _session(endpoint, "kill") as sub_session:
        received: list[tuple[str, bytes]] = []
        # A trivial callback keeps up with a fast replay (a bounded channel left undrained would not).
        sub = sub_session.declare_subscriber(
            keys.everything(), lambda s: received.append((str(s.key_expr), s.payload.to_bytes()))
        )
        play = subprocess.run(
            CLI + ["play", str(path), "--fast", "--connect", endpoint, "--run", "kill"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert play.returncode == 0, play.stderr
        assert f"played {len(prefix)} messages" in play.stderr

        assert _wait(lambda: len(received) >= len(prefix)), f"received {len(received)} of {len(prefix)}"
        sub.undeclare()
    assert received == prefix


def test_play_with_timing_and_topic_filter(recorded: tuple[str, Path, list[tuple[str, bytes]]]) -> None:
    endpoint, path, stream = recorded
    keys = Keys("rt")
    want = [(k, d) for k, d in stream if k == keys.demand("l0")]
    with _session(endpoint, "rt") as s:
        got: list[tuple[str, bytes]] = []
        sub = s.declare_subscriber(
            keys.everything(), lambda smp: got.append((str(smp.key_expr), smp.payload.to_bytes()))
        )
        play = subprocess.run(
            CLI
            + [
                "play",
                str(path),
                "--rate",
                "50",
                "--connect",
                endpoint,
                "--topics",
                keys.demand_all(),
                "--to-run",
                "rt",
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert play.returncode == 0, play.stderr
        assert _wait(lambda: len(got) >= len(want))
        sub.undeclare()
    assert got == want


def test_exclude_leaves_out_matching_keys(endpoint: str, tmp_path: Path) -> None:
    keys, path = Keys("ex"), tmp_path / "ex.mcap"
    stream = _stream(keys, 3)
    batches = [k for k, _ in stream if k.startswith(f"{keys.prefix}/replay/batches/")]
    assert batches, "the stream has sample batches to leave out"
    with _session(endpoint, "ex") as rs, _session(endpoint, "ex") as ps:
        recorder = Recorder(rs, keys, path, exclude=("replay/batches/**",)).start()
        try:
            _publish(ps, stream)
            assert _wait(lambda: recorder.written + recorder.excluded >= len(stream))
        finally:
            recorder.stop()
    assert recorder.excluded == len(batches) and recorder.written == len(stream) - len(batches)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        topics = {ch.topic for ch in summary.channels.values()}
        assert summary.metadata_indexes  # the recorder's counters, "excluded" among them
    assert topics == {k for k, _ in stream} - set(batches)
    with pytest.raises(ValueError, match="exclude pattern 'replay//x'"):
        Recorder(None, keys, tmp_path / "never.mcap", exclude=("replay//x",))  # type: ignore[arg-type]
    assert not (tmp_path / "never.mcap").exists()


def test_long_capture_is_split_into_complete_parts(endpoint: str, tmp_path: Path) -> None:
    keys, path = Keys("split"), tmp_path / "long.mcap"
    stream = _stream(keys, 12)
    with _session(endpoint, "split") as rs, _session(endpoint, "split") as ps:
        recorder = Recorder(rs, keys, path, chunk_bytes=8 << 10, split_bytes=16 << 10).start()
        try:
            _publish(ps, stream)
            assert _wait(lambda: recorder.written >= len(stream))
        finally:
            recorder.stop()
    assert len(recorder.parts) >= 2 and recorder.parts[0] == path
    assert recorder.parts[1] == tmp_path / "long.2.mcap"
    got: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
    for part in recorder.parts:
        with open(part, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            assert reader.get_summary().statistics.message_count > 0
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                assert schema is not None or channel.message_encoding == "application/octet-stream"
                got[channel.topic].append((message.sequence, message.data))
    sent: dict[str, list[bytes]] = defaultdict(list)
    for key, data in stream:
        sent[key].append(data)
    assert {k: [d for _, d in v] for k, v in got.items()} == sent  # nothing lost or repeated across parts
    assert all([s for s, _ in v] == list(range(len(v))) for v in got.values())  # sequences continue


def test_a_recorder_never_writes_over_an_existing_capture(recorded: tuple[str, Path, list[tuple[str, bytes]]]) -> None:
    """A recorder restarted after a crash (or started twice on one path) continues in the next
    free part; the file already there stays byte for byte what it was."""
    endpoint, path, stream = recorded
    before = path.read_bytes()
    keys = Keys("rt")
    with _session(endpoint, "rt") as rec_session, _session(endpoint, "rt") as pub_session:
        recorder = Recorder(rec_session, keys, path).start()
        try:
            _publish(pub_session, stream[:5])
            assert _wait(lambda: recorder.written >= 5)
        finally:
            recorder.stop()
    assert recorder.parts == [path.with_name("run.2.mcap")] and path.read_bytes() == before
    with open(recorder.parts[0], "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == 5
