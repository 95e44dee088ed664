"""bench/role_profile.py's reading of py-spy's collapsed stacks: which of our functions a sample
is charged to, and which package it was in."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location("role_profile", Path(__file__).parents[1] / "bench" / "role_profile.py")
role_profile = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(role_profile)

RAW = """\
thread (101): MainThread;main (deploy/cli.py:66);LearnerRole.run (learner/service.py:330);Learner.update (learner/loss.py:170);Tensor.backward (torch/_tensor.py:623) 30
thread (101): MainThread;main (deploy/cli.py:66);LearnerRole.run (learner/service.py:330);Learner.update (learner/loss.py:168);BranchingQNet.q_values (policy/network.py:86);Module._call_impl (torch/nn/modules/module.py:1794) 15
thread (101): MainThread;main (risnoma/deploy/cli.py:66);decode (risnoma/bus/wire/codec.py:200) 5
thread (102): Thread-1 (pyo3-closure);Thread.run (threading.py:982);Queue.put (queue.py:133) 10
thread (101): MainThread 7
not a stack line
"""


def test_samples_are_charged_to_our_deepest_function_and_the_leaf_package() -> None:
    stacks = role_profile.parse_raw(RAW)
    assert len(stacks) == 5  # the malformed line is skipped
    s = role_profile.summarise(stacks, seconds=1.0, rate=100.0)
    assert dict(s["ours"]) == {
        "learner/loss.py Learner.update": 0.30,
        "policy/network.py BranchingQNet.q_values": 0.15,
        "bus/wire/codec.py decode": 0.05,
        "(outside risnoma)": 0.10,
    }
    assert dict(s["leaf"]) == {"torch": 0.45, "risnoma": 0.05, "python": 0.10}
    assert s["python"] == pytest.approx(0.60)  # the thread-only line has no Python frame: not running Python
    assert s["threads"] == {"MainThread": 0.50, "Thread-1 (pyo3-closure)": 0.10}
