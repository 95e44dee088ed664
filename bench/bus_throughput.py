"""Bus throughput, side by side in one run: raw Zenoh vs through the bus vs with the recorder capturing.

Processes: a `risnoma router` subprocess, this publisher, a subscriber subprocess and (third case)
a `risnoma record` subprocess, all on this machine. Payload: one 256-transition TransitionBatch.
  raw:     put pre-made opaque bytes of that size; the subscriber counts samples.
  bus:     encode every batch, put with the key table's QoS; the subscriber decodes and validates.
  capture: the bus case with a recorder subscribed to the run's prefix, writing an MCAP file.
Each case is timed from the first put until the subscriber reports it got all N messages.
Goals (issue 4): bus >= 50% of raw; capture >= 90% of bus.

Usage: python bench/bus_throughput.py [--n 3000] [--batch 256]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

from risnoma.bus.net.keys import Keys, qos
from risnoma.bus.net.session import BusConfig, open_session
from risnoma.bus.testing import free_port, transition_batch
from risnoma.bus.wire.codec import decode, encode
from risnoma.bus.wire.messages import RunDims, TransitionBatch

CLI = [sys.executable, "-m", "risnoma.deploy.cli"]


def _child(mode: str, run: str, endpoint: str, n: int) -> int:
    """Subscriber: count (raw) or decode and validate (bus) n messages, then report on .../done."""
    keys, dims = Keys(run), RunDims()
    with open_session(BusConfig(connect=[endpoint], run=run)) as session:
        sub = session.declare_subscriber(keys.transitions("a0"))
        session.put(keys.metrics("bench", "ready"), b"1")
        got = 0
        for sample in sub:
            if mode == "bus":
                decode(sample.payload.to_bytes(), TransitionBatch, dims, source=str(sample.key_expr))
            got += 1
            if got == n:
                break
        session.put(keys.metrics("bench", "done"), str(got).encode())
        time.sleep(0.3)
    return 0


def _case(mode: str, endpoint: str, n: int, batch: int, record: bool) -> float:
    run = f"bench{mode}{int(record)}"
    keys = Keys(run)
    tb = transition_batch(batch)
    raw_payload = encode(tb)
    with open_session(BusConfig(connect=[endpoint], run=run)) as session:
        control = session.declare_subscriber(keys.metrics_all())
        recorder = None
        if record:
            out = os.path.join(tempfile.mkdtemp(), "bench.mcap")
            recorder = subprocess.Popen(
                CLI + ["record", "--connect", endpoint, "--run", run, "--out", out], stderr=subprocess.DEVNULL
            )
        child = subprocess.Popen([sys.executable, __file__, "--child", mode, run, endpoint, str(n)])
        try:
            assert str(control.recv().key_expr).endswith("/ready")
            pub = session.declare_publisher(keys.transitions("a0"), **qos("transitions"))
            while not pub.matching_status.matching or (record and not _alive(session, keys.alive("recorder", "0"))):
                time.sleep(0.05)
            start = time.perf_counter()
            for i in range(n):
                if mode == "raw":
                    pub.put(raw_payload)
                else:
                    tb.seq = i
                    pub.put(encode(tb))
            done = control.recv()
            elapsed = time.perf_counter() - start
            assert int(done.payload.to_bytes()) == n
        finally:
            child.wait(timeout=60)
            if recorder is not None:
                recorder.terminate()
                recorder.wait(timeout=60)
    return elapsed


def _alive(session: object, key: str) -> bool:
    """True once the liveliness token ``key`` is up (the recorder declares it after subscribing)."""
    return any(r.ok for r in session.liveliness().get(key, timeout=1.0))  # type: ignore[attr-defined]


def main() -> int:
    """Run the three cases and print msgs/s, MB/s and the ratios."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=3000, help="messages per case")
    parser.add_argument("--batch", type=int, default=256, help="transitions per message")
    parser.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        mode, run, endpoint, n = args.child
        return _child(mode, run, endpoint, int(n))
    size = len(encode(transition_batch(args.batch)))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(CLI + ["router", "--listen", endpoint], stderr=subprocess.DEVNULL)
    try:
        open_session(BusConfig(connect=[endpoint], connect_timeout_s=30)).close()
        _case("raw", endpoint, min(args.n, 300), args.batch, False)  # warm-up
        results = {}
        for name, mode, record in (
            ("raw zenoh", "raw", False),
            ("through the bus", "bus", False),
            ("bus + recorder", "bus", True),
        ):
            results[name] = _case(mode, endpoint, args.n, args.batch, record)
    finally:
        router.terminate()
        router.wait(timeout=30)
    print(
        f"payload: TransitionBatch of {args.batch} transitions = {size} bytes; {args.n} messages per case; "
        f"{os.cpu_count()} CPUs"
    )
    rates = {}
    for name, seconds in results.items():
        rates[name] = args.n / seconds
        print(f"  {name:<16} {rates[name]:>9.0f} msg/s  {rates[name] * size / 1e6:>8.1f} MB/s  ({seconds:.2f} s)")
    bus_ratio = rates["through the bus"] / rates["raw zenoh"]
    cap_ratio = rates["bus + recorder"] / rates["through the bus"]
    print(f"  bus / raw        {bus_ratio:>9.0%}   (goal >= 50%)")
    print(f"  capture / bus    {cap_ratio:>9.0%}   (goal >= 90%)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
