"""What `risnoma up` writes into the run folder beside its summary: `run.json` (what made the
run) and, after training, Algorithm 2's last line: the learned policy on every candidate set the
predictor proposed, ranked (`optimal_endpoints.json`). No torch: the ranking is a child process
(forked from the run's fork server where there is one)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
from pathlib import Path
from typing import Any

from risnoma.bus.role.options import read_toml
from risnoma.deploy.forkserver import ForkServer
from risnoma.deploy.supervisor import start_child
from risnoma.deploy.up_config import UpConfig
from risnoma.learner.optimal import describe


def write_run_record(out: Path, run: str, cfg: UpConfig, endpoint: str, launcher: Any = None) -> None:
    """`out/run.json`: what made this run (the system configuration as read, `up`'s own settings,
    the router's endpoint, the package versions and the git commit; with Ray, its nodes), so a
    figure can be traced back to it."""
    from risnoma.deploy.versions import versions

    flags = {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(cfg).items()}
    record = {
        "run": run,
        "config_file": str(cfg.config),
        "config": read_toml(cfg.config),
        "up": flags,
        "router": endpoint,
        "versions": versions(),
    }
    if launcher is not None:
        record["ray"] = {"nodes": launcher.nodes, "gpus": launcher.gpus, "connect_s": round(launcher.connect_s, 2)}
    (out / "run.json").write_text(json.dumps(record, indent=1, default=str))


def rank_candidates(out: Path, predictor: bool, forks: ForkServer | None = None) -> dict[str, Any]:
    """Algorithm 2's last line, after training: the learned policy on every candidate set the
    predictor proposed, ranked (`risnoma evaluate --endpoints`, a child process: this launcher
    imports no torch; forked from the run's fork server where there is one, which has torch
    loaded, else a fresh interpreter). Returns what the summary says about it."""
    candidates, checkpoint = out / "endpoints.json", out / "checkpoint"
    if not predictor:
        return {"skipped": "no predictor (--no-predictor): no candidate sets to rank"}
    if not candidates.exists():
        return {"skipped": f"the predictor wrote no candidate sets (see {out / 'logs' / 'predictor-0.log'})"}
    if not checkpoint.is_dir():
        return {"skipped": "the learner left no checkpoint"}
    ranked, log_path = out / "optimal", out / "logs" / "optimal.log"
    command_line = [
        "evaluate",
        "--checkpoint",
        str(checkpoint),
        "--endpoints",
        str(candidates),
        "--out",
        str(ranked),
        "--policy",
        "learned",
    ]
    print(
        "ranking the predictor's candidate sets with the learned policy (Algorithm 2's optimal pair) ...",
        flush=True,
    )
    env = dict(os.environ, OMP_NUM_THREADS="2")
    try:  # its own process group either way, as every child of `up` (deploy.supervisor)
        log_path.write_text("")
        child = start_child(command_line, log_path, env, forks if forks is not None and forks.alive() else None)
    except (OSError, ValueError, EOFError) as exc:  # no process to start, a server that went
        return {"failed": f"the ranking did not start: {exc}"}
    try:
        code = child.wait(timeout=900)
    except BaseException as exc:  # past the limit, or interrupted: the ranking goes with it
        child.signal_group(signal.SIGKILL)
        child.wait()
        if isinstance(exc, subprocess.TimeoutExpired):
            return {"failed": f"the ranking took over 900 s (see {log_path})"}
        raise
    if code != 0 or not (ranked / "optimal_endpoints.json").exists():
        return {"failed": f"`risnoma evaluate --endpoints` exited with {code} (see {log_path})"}
    shutil.copy(ranked / "optimal_endpoints.json", out / "optimal_endpoints.json")
    doc = json.loads((ranked / "optimal_endpoints.json").read_text())
    return {
        "file": str(out / "optimal_endpoints.json"),
        "figure": doc.get("figure"),
        "line": describe(doc),
        "chosen": doc["chosen"],
        "candidates": doc["candidates"],
        "arrived_count": doc["arrived_count"],
        "rule": doc["rule"],
    }


__all__ = ["rank_candidates", "write_run_record"]
