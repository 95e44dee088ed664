"""Shared test set-up: one torch thread per test process (two cores are shared by everything)."""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
if os.environ.get("COVERAGE_PROCESS_CONFIG"):  # `make test`: the processes the tests start measure themselves
    # ... with coverage paused while other packages import (tests/coverage_site/sitecustomize.py)
    _site = str(Path(__file__).with_name("coverage_site"))
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (_site, os.environ.get("PYTHONPATH")) if p)

import torch  # noqa: E402

torch.set_num_threads(1)
