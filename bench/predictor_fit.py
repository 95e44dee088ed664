"""Benchmark of the predictor: fit times at N = 90 on one thread, and `get` latency over Zenoh.

Measures (on one torch and one OpenBLAS thread):
  * ARIMA order selection and fitting (12 series, the default grid);
  * one LSTM training (early stopping);
  * the whole acceptance loop of Algorithm 1 on `drift` (usually one attempt) and on `uniform`
    (never accepted: the worst case, 1 + retries LSTM trainings);
  * the latency of a `get` on the endpoints key, answered by the real service (a subprocess that
    loads the model saved above) through a router-mode session on a free localhost port.

Goal (issue 6): the whole fit under 60 s on one thread. Run: `.venv/bin/python bench/predictor_fit.py`.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from risnoma.predictor.threads import limit_threads  # noqa: E402

limit_threads(1)

from risnoma.bus.net.keys import Keys  # noqa: E402
from risnoma.bus.net.session import BusConfig, open_session  # noqa: E402
from risnoma.bus.testing import free_port, stop_process  # noqa: E402
from risnoma.bus.wire.codec import decode  # noqa: E402
from risnoma.bus.wire.messages import Endpoints  # noqa: E402
from risnoma.predictor import arima, lstm  # noqa: E402
from risnoma.predictor.history import MinMax, generate, split  # noqa: E402
from risnoma.predictor.model import ModelConfig, fit  # noqa: E402
from risnoma.predictor.store import save  # noqa: E402

N = 90
GETS = 200


CPU: dict[str, float] = {}


def _timed(fn, name: str):
    """Run fn; return (result, wall seconds) and record its process CPU seconds under ``name``.

    CPU time is what one dedicated core would take; wall time grows when other processes share
    the two cores (the load average is printed too).
    """
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    CPU[name] = time.process_time() - c0
    return out, time.perf_counter() - t0


def fit_times() -> tuple[dict[str, float], object]:
    """Fit times in seconds, and the drift model (for the latency part)."""
    cfg = ModelConfig()
    history = generate("drift", N, seed=0)
    train = MinMax.fit(split(history).train).forward(split(history).train)
    _, arima_s = _timed(lambda: arima.fit_arima(train, cfg.arima), "arima_fit_cpu_s")
    _, lstm_s = _timed(lambda: lstm.fit_lstm(train, cfg.lstm, seed=0), "lstm_fit_cpu_s")
    drift, drift_s = _timed(lambda: fit(history, cfg, seed=0, generator="drift"), "loop_drift_cpu_s")
    uniform, uniform_s = _timed(
        lambda: fit(generate("uniform", N, seed=0), cfg, seed=0, generator="uniform"), "loop_uniform_cpu_s"
    )
    _, cand_s = _timed(drift.candidates, "candidates_cpu_s")
    return {
        **CPU,
        "arima_fit_s": arima_s,
        "lstm_fit_s": lstm_s,
        "loop_drift_s": drift_s,
        "loop_drift_attempts": len(drift.info["attempts"]),
        "loop_uniform_s": uniform_s,
        "loop_uniform_attempts": len(uniform.info["attempts"]),
        "candidates_s": cand_s,
    }, drift


def get_latency(model) -> dict[str, float]:
    """Median and 90th percentile of `get` round trips to the real service, in milliseconds."""
    run, endpoint = "bench", f"tcp/127.0.0.1:{free_port()}"
    keys = Keys(run)
    with tempfile.TemporaryDirectory() as tmp:
        save(model, Path(tmp) / "model")
        router = open_session(BusConfig(mode="router", listen=[endpoint], connect=[]))
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "risnoma.deploy.cli",
                "predictor",
                "--connect",
                endpoint,
                "--run",
                run,
                "--model",
                str(Path(tmp) / "model"),
            ],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        client = open_session(BusConfig(mode="client", connect=[endpoint], run=run))
        try:
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:  # wait until the service has loaded and snapped
                if any(r.ok is not None for r in client.get(keys.endpoints(), timeout=2.0)):
                    break
                time.sleep(0.2)
            else:
                raise RuntimeError("the predictor service never answered")
            times, size = [], 0
            for _ in range(GETS):
                t0 = time.perf_counter()
                replies = list(client.get(keys.endpoints(), timeout=2.0))
                msg = decode(replies[0].ok.payload.to_bytes(), expected=Endpoints)
                times.append((time.perf_counter() - t0) * 1e3)
                size = len(replies[0].ok.payload.to_bytes())
                assert len(msg.sets) == N
        finally:
            client.close()
            stop_process(proc)
            router.close()
    times.sort()
    return {
        "get_median_ms": statistics.median(times),
        "get_p90_ms": times[int(0.9 * len(times))],
        "get_payload_kib": size / 1024,
    }


def main() -> int:
    """Run both parts and print one JSON object (plus a readable summary on stderr)."""
    load_before = os.getloadavg()[0]
    times, model = fit_times()
    times.update(get_latency(model))
    times["load_avg_1min"] = (load_before + os.getloadavg()[0]) / 2
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in times.items()}, indent=1))
    worst = max(times["loop_drift_s"], times["loop_uniform_s"])
    print(
        f"whole fit at N={N}: {times['loop_drift_s']:.1f} s (drift), {times['loop_uniform_s']:.1f} s "
        f"(uniform, {times['loop_uniform_attempts']} attempts); goal < 60 s: {'met' if worst < 60 else 'MISSED'}",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
