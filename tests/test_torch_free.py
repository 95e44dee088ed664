"""The processes that only move bytes (router, recorder, play, `up`, `status`) never load torch:
importing it costs a process ~700 MB here, most of a small host's memory for actors."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.xdist_group("processes")  # starts processes: all such tests share one worker


@pytest.mark.parametrize(
    "module",
    [
        "risnoma.bus.net.router",
        "risnoma.bus.capture.record",
        "risnoma.bus.capture.play",
        "risnoma.bus.wire.envelope",
        "risnoma.bus.wire.control",
        "risnoma.deploy.up",
        "risnoma.deploy.up_config",
        "risnoma.deploy.run_files",
        "risnoma.deploy.fleet",
        "risnoma.deploy.actor_host",
    ],
)
def test_module_loads_without_torch(module: str) -> None:
    code = (
        f"import sys, importlib; importlib.import_module({module!r}); "
        "bad = sorted(m for m in ('torch', 'tensordict', 'torchrl') if m in sys.modules); "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"{module} loads {proc.stdout.strip()} {proc.stderr[-500:]}"


def test_envelope_reads_what_the_codec_writes() -> None:
    from risnoma.bus.testing import transition_batch
    from risnoma.bus.wire.codec import encode
    from risnoma.bus.wire.envelope import BusDecodeError, schema_of
    from risnoma.bus.wire.messages import Demand

    assert schema_of(encode(Demand("0", 3))) == ("risnoma.Demand", 1)
    assert schema_of(encode(transition_batch(4)))[0] == "risnoma.TransitionBatch"
    with pytest.raises(BusDecodeError):
        schema_of(b"\x00garbage")


def test_up_reads_every_roles_metrics_without_torch() -> None:
    """`up` and `status` decode every role's metrics as they arrive. That decode once went through
    `bus.wire.codec`, which imports torch: `up` loaded torch (and sympy) on the first metrics of a run,
    ~0.5 of a core for seconds while the learner raced (bench/role_profile.py found it)."""
    code = textwrap.dedent("""
        import sys, time
        from risnoma.bus.wire.control import encode_control
        from risnoma.bus.net.keys import Keys
        from risnoma.bus.wire.messages import Metrics
        from risnoma.bus.net.session import BusConfig, open_session
        from risnoma.deploy.fleet import Fleet
        session = open_session(BusConfig(mode="peer", connect=[], listen=[]))
        keys = Keys("torchfree")
        fleet = Fleet(session, keys)
        session.put(keys.metrics("learner", "0"), encode_control(Metrics("learner", "0", time.time(), {"updates": 7})))
        session.put(keys.metrics("actor", "1"), b'{"schema":"risnoma.Metrics","version":1}')  # forged: refused
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not (fleet.rejected and fleet.members()):
            time.sleep(0.05)
        got = {(m.role, m.ident): m.metrics for m in fleet.members()}
        session.close()
        print(got, fleet.rejected, sorted(m for m in ("torch", "tensordict", "torchrl") if m in sys.modules))
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().splitlines()[-1] == "{('learner', '0'): {'updates': 7}} 1 []", proc.stdout


def test_control_decode_agrees_with_the_codec_and_refuses_binary_messages() -> None:
    from risnoma.bus.testing import transition_batch
    from risnoma.bus.wire.codec import decode, encode
    from risnoma.bus.wire.control import decode_control
    from risnoma.bus.wire.envelope import BusDecodeError
    from risnoma.bus.wire.messages import Ack, Demand, Metrics

    for msg in (Demand("0", 3), Ack("0", {"a": [[0, 4]]}, {}), Metrics("actor", "1", 5.0, {"x": 1.5, "ok": True})):
        assert decode_control(encode(msg)) == decode(encode(msg)) == msg
    with pytest.raises(BusDecodeError, match="binary message"):
        decode_control(encode(transition_batch(4)), source="k")
    with pytest.raises(BusDecodeError, match="expected risnoma.Metrics"):
        decode_control(encode(Demand("0", 3)), Metrics)
    with pytest.raises(BusDecodeError, match="credits must be an integer"):
        decode_control(b'{"schema":"risnoma.Demand","version":1,"learner_id":"0","credits":-1}')
