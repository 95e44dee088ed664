"""The points of `risnoma reproduce`: each one a measurement that runs once and is read back.

A `Point` names what it runs (`kind`) and with what (`params`); `run_point` runs it and returns a
JSON-able result. The kinds:

- `candidates`: the LSTM-ARIMA predictor fitted once (`risnoma predictor --no-serve --out`); its
  candidate endpoint sets are the evaluation sets of every other point (the paper's pipeline: the
  robots' initial-final pairs come from the predictor).
- `prediction`: the RMSE of LSTM, ARIMA and the fusions for one history generator and N
  (`predictor.report.run_report`, several seeds).
- `planners`: the `rate-aware`, `shortest`, `greedy` and `random` policies and the upper bound on
  one room (scheme, K, decoding order), rolled out on the evaluation sets.
- `train`: one algorithm trained by the single-process trainer (`learner.train.train`, one core),
  its episode curve kept, its greedy policy evaluated.
- `up`: D3QN trained by the distributed system (`risnoma up`: router, replay, learner, predictor,
  actors), its checkpoint evaluated on the evaluation sets (and, for RIS-NOMA, under the three
  decoding orders).

Every learned point keeps its evaluation (`report.json`, `trajectories.json`, figures) under
`<out>/runs/<point>/eval*/`, which the figures read back.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

PLANNERS = ("rate-aware", "shortest", "greedy", "random")
ORDERS = ("optimal", "random", "fixed")
ID_KEYS = ("generator", "n", "algo", "scheme", "elements", "order", "seed")  # what tells two points apart


@dataclass(frozen=True)
class Point:
    """One measurement: `kind` and its `params`; `cores` it keeps busy; `estimate_s` of wall time."""

    kind: str
    params: dict[str, Any] = field(default_factory=dict, hash=False, compare=False)
    cores: int = 1
    estimate_s: float = 10.0

    @property
    def id(self) -> str:
        """A file-name-safe name, unique in a plan: kind then the params in order."""
        parts = [self.kind] + [f"{k}={v}" for k, v in self.params.items() if k in ID_KEYS]
        return "_".join(parts)

    def spec(self) -> dict[str, Any]:
        """What decides the result: a point read back must have been run with the same spec."""
        return {"kind": self.kind, "params": self.params}


def _room(scheme: str, elements: int, order: str = "optimal") -> Any:
    """The system's room (deploy/local.toml's [room]: its observation...) with this point's scheme, K and order."""
    from risnoma.deploy.up_config import DEFAULT_CONFIG
    from risnoma.policy.room_config import RoomConfig

    return RoomConfig.from_toml(DEFAULT_CONFIG).replace(scheme=scheme, elements=elements, order=order)


def read_sets(out: Path, count: int) -> np.ndarray:
    """The first `count` candidate endpoint sets of the `candidates` point: the evaluation sets."""
    from risnoma.learner.evaluate import load_endpoint_file

    sets = load_endpoint_file(out / "candidates.json")
    return sets[:count]


def _fresh(folder: Path) -> Path:
    """An empty `folder`: a point cut short before left files a re-run would append to."""
    import shutil

    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    return folder


def _with_totals(mean: dict[str, Any], per_set: list[float]) -> dict[str, Any]:
    """A policy's means plus the robots' total path and each set's sum-rate (what the figures read)."""
    return {
        **mean,
        "total_path_length": float(sum(mean["path_length"])),
        "per_set_sum_rate": [float(v) for v in per_set],
    }


def _mean(reports: list[Any]) -> dict[str, Any]:
    from risnoma.actors.room import mean_report

    return _with_totals(mean_report(reports), [r.sum_rate for r in reports])


def run_candidates(p: dict[str, Any], out: Path, log: Path) -> dict[str, Any]:
    """Fit the predictor once and write its candidate sets to `out/candidates.json`."""
    cmd = [
        sys.executable,
        "-m",
        "risnoma.deploy.cli",
        "predictor",
        "--no-serve",
        "--out",
        str(out / "candidates.json"),
        *p["flags"],
    ]
    with open(log, "w") as f:
        proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, timeout=1800)
    if proc.returncode != 0:
        raise RuntimeError(f"the predictor exited {proc.returncode}: see {log}")
    doc = json.loads((out / "candidates.json").read_text())
    sets = np.asarray(doc["sets"] if isinstance(doc, dict) else doc)
    return {
        "sets": int(len(sets)),
        "file": str(out / "candidates.json"),
        "starts_min": sets[:, :, :2].reshape(-1, 2).min(0).tolist(),
        "starts_max": sets[:, :, :2].reshape(-1, 2).max(0).tolist(),
        "goals_min": sets[:, :, 2:].reshape(-1, 2).min(0).tolist(),
        "goals_max": sets[:, :, 2:].reshape(-1, 2).max(0).tolist(),
    }


def run_prediction(p: dict[str, Any], out: Path, log: Path) -> dict[str, Any]:
    """RMSE of every predictor model for one generator and N, averaged over `seeds` (with `arima`: that
    one ARIMA order instead of the search)."""
    import logging

    from rich.console import Console

    from risnoma.predictor.arima import ARIMAConfig
    from risnoma.predictor.model import ModelConfig
    from risnoma.predictor.report import ReportConfig, run_report

    logging.getLogger("predictor.model").setLevel(logging.ERROR)
    model = ModelConfig()
    if "arima" in p:  # one order, no search (the smoke profile)
        a, d, q = p["arima"]
        model = ModelConfig(arima=ARIMAConfig(p=(a,), d=(d,), q=(q,)))
    cfg = ReportConfig(n=(p["n"],), generator=p["generator"], seeds=p["seeds"], model=model)
    return run_report(cfg, Console(file=open(os.devnull, "w")))[0]


def run_planners(p: dict[str, Any], out: Path, log: Path) -> dict[str, Any]:
    """Every planner and the bound on one room, on the evaluation sets."""
    from risnoma.actors.room import RoomEnv
    from risnoma.actors.room.bound import trajectory_upper_bound
    from risnoma.learner.evaluate import evaluate_policy

    room = _room(p["scheme"], p["elements"], p.get("order", "optimal"))
    sets = read_sets(out, p["sets"])
    env = RoomEnv(room, batch_size=[len(sets)], seed=0)
    result: dict[str, Any] = {name: _mean(evaluate_policy(room, name, sets, env=env)) for name in PLANNERS}
    result["bound"] = {"sum_rate": float(trajectory_upper_bound(room, sets).mean())}
    return result


def _evaluate_learned(checkpoint: Path, room: Any, sets: np.ndarray, folder: Path) -> dict[str, Any]:
    """The learned policy of `checkpoint` on `sets`: its means, with report/trajectories under `folder`."""
    from rich.console import Console

    from risnoma.learner.evaluate import evaluate_run

    quiet = Console(file=open(os.devnull, "w"))
    summary = evaluate_run(checkpoint, room, sets=sets, out=folder, policies=("learned",), console=quiet)
    return _with_totals(summary["learned"]["mean"], [e["sum_rate"] for e in summary["learned"]["episodes"]])


def run_train(p: dict[str, Any], out: Path, log: Path) -> dict[str, Any]:
    """One algorithm trained in one process; its episode curve and its greedy evaluation."""
    import logging

    from risnoma.learner.train import system_defaults, train

    logging.basicConfig(
        filename=log, level=logging.INFO, force=True, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    room = _room(p["scheme"], p["elements"])
    folder = _fresh(out / "runs" / p["_id"])
    started = time.monotonic()
    defaults = system_defaults()  # deploy/local.toml's [learner] and [replay], as `risnoma train` alone
    cfg = dataclasses.replace(
        defaults,
        learner=dataclasses.replace(defaults.learner, algo=p["algo"]),
        frames=p["frames"],
        seed=p["seed"],
        out=folder,
        progress=False,
        eval_episodes=0,
    )
    result = train(cfg, room)
    train_s = time.monotonic() - started
    with open(folder / "episodes.csv", newline="") as f:
        episodes = list(csv.DictReader(f))
    evaluation = _evaluate_learned(folder / "checkpoint", room, read_sets(out, p["sets"]), folder / "eval")
    return {
        "train_s": round(train_s, 1),
        "counters": result.counters,
        "learned": evaluation,
        "curve": {
            "episode": [int(e["episode"]) for e in episodes],
            "return": [round(float(e["return"]), 4) for e in episodes],
            "sum_rate": [round(float(e["sum_rate"]), 3) for e in episodes],
        },
    }


def _up_config(p: dict[str, Any], path: Path) -> Path:
    """The system configuration of `risnoma up` for this point: deploy/local.toml with [room] set."""
    import tomli_w

    from risnoma.deploy.up_config import DEFAULT_CONFIG

    with open(DEFAULT_CONFIG, "rb") as f:
        config = tomllib.load(f)
    config["room"].update(scheme=p["scheme"], elements=p["elements"])
    path.write_bytes(tomli_w.dumps(config).encode())
    return path


def run_up(p: dict[str, Any], out: Path, log: Path) -> dict[str, Any]:
    """D3QN trained by `risnoma up` (every role its own process), then evaluated."""
    folder = _fresh(out / "runs" / p["_id"])
    config = _up_config(p, folder.parent / f"{p['_id']}.toml")
    from risnoma.deploy.up_config import up_command

    run = "repro-" + p["_id"].replace("=", "").replace("_", "-").replace(".", "")
    cmd = up_command(config, run, folder, "--actors", str(p["actors"]), "--no-view", *p["budget"])
    started = time.monotonic()
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            rc = proc.wait()
        except BaseException:  # stopped: let `up` stop its roles in order, as on Ctrl-C
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
            raise
    wall_s = time.monotonic() - started
    summary = json.loads((folder / "summary.json").read_text()) if (folder / "summary.json").exists() else {}
    if rc != 0 or not summary.get("ok"):
        problems = "; ".join(summary.get("problems", [])) or f"exit status {rc}"
        raise RuntimeError(f"risnoma up failed ({problems}): see {log}")
    room = _room(p["scheme"], p["elements"])
    sets = read_sets(out, p["sets"])
    result: dict[str, Any] = {
        "wall_s": round(wall_s, 1),
        "learner": summary.get("learner"),
        "transitions": summary.get("transitions"),
        "restarts": summary.get("restarts"),
        "optimal_pair": (summary.get("optimal_pair") or {}).get("chosen"),
        "learned": _evaluate_learned(folder / "checkpoint", room, sets, folder / "eval"),
    }
    if room.access == "noma" and p.get("orders"):
        result["orders"] = {
            o: _evaluate_learned(
                folder / "checkpoint", _room(p["scheme"], p["elements"], o), sets, folder / f"eval-{o}"
            )
            for o in ORDERS
            if o != "optimal"
        }
        result["orders"]["optimal"] = result["learned"]
    return result


RUNNERS = {
    "candidates": run_candidates,
    "prediction": run_prediction,
    "planners": run_planners,
    "train": run_train,
    "up": run_up,
}


def run_point(point: Point, out: Path) -> dict[str, Any]:
    """Run one point; returns its record (spec, result, wall time). Errors propagate."""
    (out / "logs").mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    result = RUNNERS[point.kind]({**point.params, "_id": point.id}, out, out / "logs" / f"{point.id}.log")
    return {
        "id": point.id,
        **point.spec(),
        "result": result,
        "wall_s": round(time.monotonic() - started, 1),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }


def worker_init() -> None:
    """A pool worker: one torch thread (two cores are shared by every worker), Ctrl-C left to the
    parent, SIGTERM (the pool's terminate) at its default whatever the process it came from set."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    import logging

    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its buffer-init INFO lines would fill the view
    from risnoma.predictor.threads import limit_threads

    limit_threads(1)


def run_in_worker(args: tuple[dict[str, Any], str]) -> tuple[str, dict[str, Any] | None, str | None]:
    """Pool entry: (point id, record or None, error line or None); a failure is reported, not raised."""
    data, out = args
    point = Point(**data)
    try:
        return point.id, run_point(point, Path(out)), None
    except Exception as exc:  # the parent names the point and its log; the other points go on
        return point.id, None, f"{type(exc).__name__}: {exc}"


def as_dict(point: Point) -> dict[str, Any]:
    """The point as plain data (what crosses into a pool worker)."""
    return asdict(point)
