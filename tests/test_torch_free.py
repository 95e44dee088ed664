"""The processes that only move bytes (router, recorder, play, `up`, `status`) never load torch:
importing it costs a process ~700 MB here, most of a small host's memory for actors."""
from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.parametrize("module", ["risnoma.bus.router", "risnoma.bus.capture", "risnoma.bus.play",
                                    "risnoma.bus.wire", "risnoma.deploy.up", "risnoma.deploy.fleet",
                                    "risnoma.deploy.actor_host"])
def test_module_loads_without_torch(module: str) -> None:
    code = (f"import sys, importlib; importlib.import_module({module!r}); "
            "bad = sorted(m for m in ('torch', 'tensordict', 'torchrl') if m in sys.modules); "
            "print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"{module} loads {proc.stdout.strip()} {proc.stderr[-500:]}"


def test_envelope_reads_what_the_codec_writes() -> None:
    from risnoma.bus.codec import encode
    from risnoma.bus.messages import Demand
    from risnoma.bus.testing import transition_batch
    from risnoma.bus.wire import BusDecodeError, schema_of

    assert schema_of(encode(Demand("0", 3))) == ("risnoma.Demand", 1)
    assert schema_of(encode(transition_batch(4)))[0] == "risnoma.TransitionBatch"
    with pytest.raises(BusDecodeError):
        schema_of(b"\x00garbage")
