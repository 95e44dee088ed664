"""Hostile messages at volume against a live system: every one rejected and counted, no role down.

    python bench/fuzz.py [--count 100000] [--keep-out DIR]

Starts `risnoma up --actors 1 --no-predictor` (real processes), waits until it trains, then a plain
Zenoh client (no project session, no codec on its side of the wire beyond building seeds) puts
`--count` malformed or hostile messages on each key a role subscribes to: random bytes, real
messages truncated, their length prefix or header bit-flipped, a wrong schema or version, huge
declared shapes, NaN/inf in finite fields, indices out of range, wrong dimensions, and a few
payloads over the 64 MiB limit. Each mutation is invalid by construction (a bit flip in tensor
data could leave a valid message: flips go to the envelope only). Then it stops the run with
Ctrl-C and prints, per key, what was sent, what Zenoh delivered (a second plain client, the
witness, counts the hostile messages by their attachment; the storm waits for it after each key,
since a client that closes its session discards what it still queues) and what the receiving
roles counted as rejected or dropped (by key and kind: a drop of a legitimate message in the
flood counts too), the learner's updates before and after, restarts, and each role's peak memory
(PSS) from the summary. The verdict: every message sent delivered, every one delivered counted.
Valid-but-hostile messages (a well-formed network with the next version) are not rejected by
validation: that is access control's job (Zenoh mTLS + ACL).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import torch
import zenoh
from _harness import DeliveryWitness

from risnoma.bus.net.keys import Keys
from risnoma.bus.role.options import read_status
from risnoma.bus.testing import free_port, plain_zenoh_config, small_system_config, transition_batch
from risnoma.bus.wire.codec import encode
from risnoma.bus.wire.messages import Ack, Demand, Endpoints, PriorityUpdate, RunDims, SampleBatch, Weights
from risnoma.deploy.up_config import up_command

DIMS = RunDims(23, (8, 8, 8, 8, 5, 5, 5, 4, 4, 4))
CONFIG = small_system_config(connect_timeout_s=120.0)
TAG = b"risnoma-fuzz"  # the attachment that tells the witness a hostile message


def _st_parts(data: bytes) -> tuple[int, dict, bytes]:
    n = int.from_bytes(data[:8], "little")
    return n, json.loads(data[8 : 8 + n]), data[8 + n :]


def _st_join(header: dict, body: bytes) -> bytes:
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + body


def binary_mutations(seed: bytes, rng: random.Random, finite_field: str | None) -> list:
    """Functions seed -> invalid bytes for a safetensors message."""
    n, header, body = _st_parts(seed)

    def meta(**changes) -> bytes:
        h = json.loads(json.dumps(header))
        h["__metadata__"].update(changes)
        return _st_join(h, body)

    def huge() -> bytes:
        h = json.loads(json.dumps(header))
        name = next(k for k in h if k != "__metadata__")
        h[name]["shape"] = [10**12] + h[name]["shape"][1:]
        return _st_join(h, body)

    def flip_envelope() -> bytes:
        data = bytearray(seed)
        i = rng.randrange(0, 8)  # the header length: any change breaks the framing
        data[i] ^= 1 << rng.randrange(8)
        return bytes(data)

    def non_finite() -> bytes:
        h = header[finite_field]
        start, end = h["data_offsets"]
        data = bytearray(body)
        data[start : start + 4] = torch.tensor([float("nan")], dtype=torch.float32).numpy().tobytes()
        return _st_join(header, bytes(data))

    out = [
        lambda: rng.randbytes(rng.randrange(0, 512)),
        lambda: seed[: rng.randrange(1, len(seed))],
        flip_envelope,
        lambda: meta(schema="risnoma.Nope"),
        lambda: meta(version="999"),
        huge,
    ]
    if finite_field:
        out.append(non_finite)
    return out


def json_mutations(seed: bytes, rng: random.Random, bad_fields: list[dict]) -> list:
    doc = json.loads(seed)
    out = [
        lambda: rng.randbytes(rng.randrange(0, 256)),
        lambda: seed[: rng.randrange(1, len(seed))],
        lambda: json.dumps({**doc, "schema": "risnoma.Nope"}).encode(),
        lambda: json.dumps({**doc, "version": 999}).encode(),
        lambda: seed.replace(b"}", b', "x": NaN}', 1),
    ]
    out += [(lambda f=f: json.dumps({**doc, **f}).encode()) for f in bad_fields]
    return out


def seeds(run: str, rng: random.Random) -> dict[str, tuple[str, list, list[str]]]:
    """key -> (what, mutations, status counters of the receivers that count its rejections (a+b: the sum
    of two, rejected and dropped-when-full, both counted); "~" marks a
    latest-value subscriber (a ring channel of one): it sees only the newest message, so it counts
    the rejected ones it saw, not every one sent)."""
    keys = Keys(run)
    batch = transition_batch(8, DIMS, actor_id="fuzz")
    sample = SampleBatch(batch=batch, index=torch.arange(8), priority_weight=torch.ones(8), learner_id="0", seq=0)
    wrong_dims = transition_batch(8, RunDims(5, (8, 5)), actor_id="fuzz")
    tiny = Weights(5, {"trunk.0.weight": torch.zeros(2, 2)}, "0")  # not this network: refused by shape
    prio = PriorityUpdate(torch.tensor([10**9, -3]), torch.tensor([1.0, 1.0]), "0")  # indices out of range
    out = {
        keys.transitions("fuzz"): (
            "transitions",
            binary_mutations(encode(batch), rng, "observation") + [lambda: encode(wrong_dims)],
            [f"replay-0:rejected_by_source.{keys.transitions('fuzz')}+inbox_dropped_by_kind.transitions"],
        ),
        keys.batches("0"): (
            "sample batches",
            binary_mutations(encode(sample), rng, "observation"),
            ["learner-0:batches_rejected+batches_dropped"],
        ),
        keys.weights(): (
            "weights",
            binary_mutations(encode(tiny), rng, None) + [lambda: encode(tiny)],
            ["~actor-0:weights_rejected"],
        ),
        keys.priorities(): (
            "priorities",
            binary_mutations(encode(prio), rng, "priority") + [lambda: encode(prio)],
            [f"replay-0:rejected_by_source.{keys.priorities()}+inbox_dropped_by_kind.priorities"],
        ),
        keys.demand("fuzz"): (
            "demand",
            json_mutations(encode(Demand("fuzz", 2)), rng, [{"credits": -5}, {"credits": 2.5}, {"learner_id": "a/b"}]),
            [f"replay-0:rejected_by_source.{keys.demand('fuzz')}+inbox_dropped_by_kind.demand"],
        ),
        keys.endpoints(): (
            "endpoints",
            json_mutations(
                encode(Endpoints([[[1.0, 5.5, 2.0, 0.5]] * 3], {})),
                rng,
                [{"sets": []}, {"sets": [[[1e9, 5.5, 2.0, 0.5]] * 3]}],
            ),
            ["~actor-0:endpoints_rejected", "~learner-0:endpoints_rejected"],
        ),
        keys.acks(): (
            "acks",
            json_mutations(
                encode(Ack("0", {"0": [[0, 1]]}, {})),
                rng,
                [{"acked": {"0": [[5, 2]]}}, {"acked": {"0": [7]}}, {"refused": []}, {"acked": {"0": [[-1, 3]]}}],
            ),
            ["~actor-0:acks_rejected"],
        ),
    }
    return out


def counters(status: Path) -> dict[str, dict]:
    """name -> counters of the newest incarnation's status file."""
    out = {}
    for path in sorted(status.glob("*.json")):
        name, _, _ = path.name.rpartition(".json")[0].rpartition(".")
        doc = read_status(path) or {}
        out[name] = doc.get("counters", {})
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--count", type=int, default=100_000, help="hostile messages per key")
    p.add_argument("--oversized", type=int, default=3, help="payloads over the 64 MiB limit per binary key")
    p.add_argument("--keep-out", type=Path, default=None, help="keep the run folder here")
    p.add_argument("--verbose", action="store_true", help="print the receivers' counters after each key")
    args = p.parse_args()
    torch.set_num_threads(1)
    rng = random.Random(0)
    out = args.keep_out or Path(tempfile.mkdtemp(prefix="risnoma-fuzz-"))
    out.mkdir(parents=True, exist_ok=True)
    (out / "fuzz.toml").write_text(CONFIG)
    run, port = f"fuzz{os.getpid()}", free_port()
    up = subprocess.Popen(
        up_command(
            out / "fuzz.toml",
            run,
            out / run,
            "--actors",
            "1",
            "--minutes",
            "60",
            "--no-predictor",
            "--no-view",
            port=port,
        ),
        stdout=open(out / "up.log", "w"),
        stderr=subprocess.STDOUT,
    )
    status = out / run / "status"
    watcher: DeliveryWitness | None = None
    try:
        deadline = time.monotonic() + 300
        while counters(status).get("learner-0", {}).get("updates", 0) < 50:
            if up.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"the system did not start training; see {out / 'up.log'}")
            time.sleep(1)
        before = counters(status)
        conf = plain_zenoh_config(f"tcp/127.0.0.1:{port}")
        # A witness (`_harness.DeliveryWitness`): the storm waits on it after each key, so what a
        # receiver did not count was delivered and not counted by the role.
        watcher = DeliveryWitness(f"tcp/127.0.0.1:{port}", list(seeds(run, random.Random(0))), TAG)
        witnessed = watcher.counts
        sent: dict[str, int] = {}
        started = time.monotonic()
        with zenoh.open(conf) as session:
            for key, (what, mutations, receivers) in seeds(run, rng).items():
                pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                pool = [mutations[i % len(mutations)]() for i in range(min(args.count, 4000))]  # built once
                t0 = time.monotonic()
                for i in range(args.count):
                    pub.put(pool[i % len(pool)], attachment=TAG)
                big = args.oversized if what in ("transitions", "sample batches", "weights") else 0
                for _ in range(big):
                    pub.put(b"\x00" * (65 << 20), attachment=TAG)
                sent[key] = args.count + big
                # Put returns once the message is queued in this client: wait until the router has
                # delivered it (closing the session earlier discards what is still queued).
                watcher.wait(key, sent[key], 120)
                pub.undeclare()
                print(
                    f"{what:>15}: {sent[key]:,} hostile messages in {time.monotonic() - t0:.0f} s, "
                    f"{witnessed.get(key, 0):,} delivered",
                    flush=True,
                )
                if args.verbose:
                    time.sleep(3)
                    now = counters(status)
                    print(
                        "   ",
                        {r: now.get(r.lstrip("~").split(":")[0], {}).get(r.split(":")[1]) for r in receivers},
                        flush=True,
                    )
        fuzz_s = time.monotonic() - started
        expected = {}
        for key, (_what, _, receivers) in seeds(run, random.Random(0)).items():
            for r in receivers:
                expected.setdefault(r, 0)
                expected[r] += sent[key]

        def rejected(snapshot: dict, receiver: str) -> int:
            """a+b: rejected, or dropped and counted when full; a.b: b of the table a (by kind)."""
            role, names = receiver.lstrip("~").split(":")

            def value(counts: dict, name: str) -> int:
                for part in name.split("."):
                    counts = counts.get(part, 0) if isinstance(counts, dict) else 0
                return int(counts) if isinstance(counts, int | float) else 0

            return sum(value(snapshot.get(role, {}), c) - value(before.get(role, {}), c) for c in names.split("+"))

        deadline = time.monotonic() + 120  # let the roles work through their queues
        while time.monotonic() < deadline:
            now = counters(status)
            if all(rejected(now, r) >= n for r, n in expected.items() if not r.startswith("~")):
                break
            time.sleep(2)
        time.sleep(10)  # training goes on after the storm
        after = counters(status)
    finally:
        if watcher is not None:
            watcher.close()
        up.send_signal(signal.SIGINT)
        up.wait(300)
    summary = json.loads((out / run / "summary.json").read_text())
    # A latest-value subscriber reads its newest message when it next looks (the learner before an
    # evaluation: with this configuration the final one, at the stop): its count from the end.
    final = counters(status)
    print(
        f"\n{sum(sent.values()):,} hostile messages in {fuzz_s:.0f} s "
        f"({sum(sent.values()) / fuzz_s:,.0f}/s) onto {len(sent)} keys"
    )
    print(
        f"{'receiver:counter':>60} {'sent':>10} {'delivered':>10} {'rejected':>10}"
        "  (delivered: the hostile ones a plain client subscribed to the key received; ~: latest-value subscriber, sees the newest only)"
    )
    ok = all(witnessed.get(k, 0) == n for k, n in sent.items())  # Zenoh delivered every one
    keys_of: dict[str, list[str]] = {}  # receiver -> the keys it counts for
    for key, (_w, _m, rs) in seeds(run, random.Random(0)).items():
        for r in rs:
            keys_of.setdefault(r, []).append(key)
    for r, n in expected.items():
        got = rejected(final if r.startswith("~") else after, r)
        delivered = sum(witnessed.get(k, 0) for k in keys_of[r])
        ok &= got >= delivered if not r.startswith("~") else got >= 1
        shown = r.replace(f"risnoma/{run}/", "").replace("rejected_by_source.", "rejected:")
        print(f"{shown:>60} {n:>10,} {delivered:>10,} {got:>10,}")
    va, vb = after["actor-0"].get("weights_version", 0), before["actor-0"].get("weights_version", 0)
    ok &= va > vb
    print(f"actor weights version: {vb} before, {va} after (it kept following the learner: {va > vb})")
    lb, la = before["learner-0"]["updates"], after["learner-0"]["updates"]
    print(
        f"learner updates: {lb} before, {la} after, {summary['learner']['updates']} at the end (training went on: "
        f"{la > lb})"
    )
    print(f"restarts: {summary['restarts']}; run ok: {summary['ok']}; problems: {summary['problems']}")
    print("peak memory (PSS, MB): " + ", ".join(f"{k} {v:.0f}" for k, v in summary.get("pss_mb", {}).items()))
    print(f"every hostile message rejected and counted: {ok}; run folder {out / run}")
    raise SystemExit(0 if ok and summary["ok"] and la > lb else 1)


if __name__ == "__main__":
    main()
