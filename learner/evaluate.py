"""`risnoma evaluate`: roll out the learned policy or a baseline on fixed endpoint sets and report
room.md section 8 per episode and on average; optionally the figures.

Python entry points: `learned_policy(learner)` (greedy masked policy over a trained network),
`evaluate_policy(room, name, ...)` (one policy, one list of `EpisodeReport`) and `evaluate_run(...)`
(the learned policy against every baseline on the same endpoints, what `risnoma train` and
`risnoma run` call after training; with `diagnose`, where the learned rate is lost:
`learner.diagnose`).
"""

from __future__ import annotations

import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
import torch
import tyro
from rich.console import Console
from rich.table import Table
from tensordict import TensorDictBase

from risnoma.learner.checkpoint import load_checkpoint, read_state
from risnoma.learner.loss import Learner

if TYPE_CHECKING:  # the simulator is imported lazily: `risnoma train --help` stays fast
    from risnoma.policy.room_config import RoomConfig

log = logging.getLogger("risnoma.learner")

POLICY_NAMES = ("learned", "rate-aware", "shortest", "greedy", "random")
_COLUMNS = ("sum_rate", "episode_return", "steps", "path_length", "qos_violations", "refused", "arrived")
_HEADERS = ("sum-rate", "return", "steps", "path m", "QoS", "refused", "arrived")


def learned_policy(learner: Learner) -> Any:
    """The trained network as a greedy masked policy `td -> td` writing "action"."""

    @torch.no_grad()
    def policy(td: TensorDictBase) -> TensorDictBase:
        return learner.act(td)

    return policy


def room_of_checkpoint(checkpoint: str | Path) -> RoomConfig:
    """The `RoomConfig` a checkpoint was trained on."""
    from risnoma.policy.room_config import RoomConfig

    state = read_state(checkpoint)
    if not state.get("room"):
        raise ValueError(f"{checkpoint}: the checkpoint holds no room configuration; pass --config")
    return RoomConfig.from_dict(state["room"])


def load_endpoint_file(path: str | Path) -> np.ndarray:
    """Endpoint sets from JSON: a list [S][X][4] (metres), or an object with "sets"/"endpoint_sets"."""
    data = json.loads(Path(path).read_text())
    if isinstance(data, dict):
        data = data.get("sets", data.get("endpoint_sets"))
    arr = np.asarray(data, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[-1] != 4:
        raise ValueError(f"{path}: expected endpoint sets of shape [S, X, 4], got {arr.shape}")
    return arr


def evaluate_policy(
    room: RoomConfig, name: str, sets: np.ndarray, learner: Learner | None = None, seed: int = 0, env: Any = None
) -> list[Any]:
    """Roll out the policy `name` once on each endpoint set; returns one `EpisodeReport` each.

    `env`: a `RoomEnv` of batch len(sets) to reuse (building one computes the room's geodesics)."""
    from risnoma.actors.room import POLICIES, random_policy, run_episodes

    if name == "learned":
        if learner is None:
            raise ValueError("the learned policy needs a checkpoint")
        if learner.nvec != tuple(room.nvec) or learner.obs_dim != room.obs_dim:
            raise ValueError(f"the checkpoint's network (nvec {learner.nvec}) does not fit the room (nvec {room.nvec})")
        policy = learned_policy(learner)
    elif name == "random":
        policy = random_policy(room, seed=seed)
    elif name in POLICIES:
        policy = POLICIES[name](room)
    else:
        raise ValueError(f"unknown policy {name!r}; choose one of {', '.join(POLICY_NAMES)}")
    return run_episodes(room, policy, sets, seed=seed, env=env)


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, list):
        return f"{sum(value) / max(len(value), 1):.1f}"  # mean over robots (JSON keeps each)
    if isinstance(value, float):
        return f"{value:.1f}"
    return str(value)


def print_table(title: str, rows: dict[str, dict[str, Any]], console: Console | None = None) -> None:
    """A rich table of one row per episode (or per policy) over the section 8 scalars."""
    table = Table(title=title, caption="path m: mean per robot; QoS: robot-steps below R_bar")
    table.add_column("", no_wrap=True, min_width=10)
    for header in _HEADERS:
        table.add_column(header, justify="right", no_wrap=True)
    for label, row in rows.items():
        table.add_row(label, *[_fmt(row.get(c, "")) for c in _COLUMNS])
    (console or Console()).print(table)


def summarise(reports: list[Any]) -> dict[str, Any]:
    """Per-episode scalars and their means (arrival as a fraction)."""
    from risnoma.actors.room import mean_report

    return {"episodes": [r.summary() for r in reports], "mean": mean_report(reports)}


def write_figures(room: RoomConfig, reports: dict[str, list[Any]], out: Path, episode: int = 0) -> list[Path]:
    """Trajectory figure per policy and one per-step rate plot, for episode `episode`."""
    from risnoma.learner.plots import rates_figure, trajectory_figure

    out.mkdir(parents=True, exist_ok=True)
    paths = [
        trajectory_figure(
            room,
            reps[episode],
            out / f"trajectory_{name}.png",
            f"{name}: sum-rate {reps[episode].sum_rate:.1f} bit/s/Hz, {reps[episode].steps} steps",
        )
        for name, reps in reports.items()
    ]
    paths.append(rates_figure({n: r[episode] for n, r in reports.items()}, out / "rates.png", room.robots))
    return paths


STEP_FIELDS = ("positions", "phases", "powers", "order", "rates")


def evaluate_run(
    checkpoint: str | Path | None,
    room: RoomConfig,
    episodes: int = 10,
    seed: int = 1234,
    out: str | Path | None = None,
    policies: tuple[str, ...] = POLICY_NAMES,
    sets: np.ndarray | None = None,
    console: Console | None = None,
    per_episode: bool = False,
    rank: str | None = None,
    rank_out: Path | None = None,
    source: str = "",
    diagnose: bool = False,
) -> dict[str, dict[str, Any]]:
    """Every policy in `policies` on the same endpoint sets; prints the mean table (and with
    `per_episode` one table per policy), writes `report.json` (per-episode scalars and means),
    `trajectories.json` (every step's positions, phases, powers, order, rates) and the figures
    under `out`; with `rank`, that policy's rollouts ranked into `rank_out`/optimal_endpoints.json
    (returned under "optimal"); with `diagnose` (needs `checkpoint`), `learner.diagnose.diagnose` on
    the same sets, printed and returned (and in report.json) under "diagnosis".
    Returns {policy: {"episodes": [...], "mean": {...}}}."""
    from risnoma.actors.room import RoomEnv

    if sets is None:
        env = RoomEnv(room, batch_size=[episodes], seed=seed)
        sets = env.draw_endpoint_sets(episodes)
    else:
        env = RoomEnv(room, batch_size=[len(sets)], seed=seed)
    if diagnose and checkpoint is None:
        raise ValueError("--diagnose needs --checkpoint PATH")
    wanted = diagnose or "learned" in policies
    learner = load_checkpoint(checkpoint)[0] if checkpoint is not None and wanted else None
    reports = {}
    for name in policies:
        if name == "learned" and learner is None:
            continue
        reports[name] = evaluate_policy(room, name, sets, learner, seed=seed, env=env)
        log.info("evaluated %s on %d endpoint sets", name, len(sets))
    summary = {name: summarise(reps) for name, reps in reports.items()}
    bound = None
    if room.fading == "mean":  # what no policy can exceed (actors.room.bound), to say how far each is
        from risnoma.actors.room.bound import trajectory_upper_bound

        bound = trajectory_upper_bound(room, sets, seed=seed).tolist()
    if per_episode:
        for name, s in summary.items():
            print_table(f"{name}: per episode", {f"episode {i}": e for i, e in enumerate(s["episodes"])}, console)
    rows = {n: s["mean"] for n, s in summary.items()}
    if bound is not None:
        rows["upper bound"] = {"sum_rate": float(np.mean(bound))}
    print_table(f"mean over {len(sets)} episodes (same endpoints)", rows, console)
    diagnosis = None
    if diagnose:
        from risnoma.learner.diagnose import diagnose as diagnose_rate
        from risnoma.learner.diagnose import print_diagnosis

        assert learner is not None
        diagnosis = diagnose_rate(room, learner, sets, seed=seed, env=env)
        print_diagnosis(diagnosis, console)
        log.info("diagnosed the learned policy on %d endpoint sets", len(sets))
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        doc = {"endpoints": sets.tolist(), "policies": summary, "upper_bound_sum_rate": bound}
        if diagnosis is not None:
            doc["diagnosis"] = diagnosis
        (out / "report.json").write_text(json.dumps(doc, indent=2))
        # room.md section 8 per step: positions (incl. start), phases, power levels, decoding order, rates
        steps = {name: [{k: getattr(r, k) for k in STEP_FIELDS} for r in reps] for name, reps in reports.items()}
        (out / "trajectories.json").write_text(json.dumps({"endpoints": sets.tolist(), "policies": steps}))
        write_figures(room, reports, out)
        log.info("evaluation written to %s", out)
    if rank is not None:  # Algorithm 2's last line: the optimal pair among these sets, under `rank`
        from risnoma.learner.optimal import write_optimal

        doc = write_optimal(room, sets, reports[rank], rank, Path(rank_out or out or "."), source, bound)
        summary["optimal"] = doc
    if diagnosis is not None:  # added last: report.json keeps it beside "policies", not among them
        summary["diagnosis"] = diagnosis
    return summary


@dataclass
class EvaluateConfig:
    """Roll out the learned policy or a baseline on fixed endpoint sets; with --endpoints, rank every
    candidate set (the optimal pair). Example: risnoma evaluate --checkpoint runs/R/checkpoint --policy all --out runs/R/eval"""

    checkpoint: Path | None = None
    """checkpoint folder of a trained network (needed by --policy learned; gives the room too)"""
    policy: Literal["learned", "rate-aware", "shortest", "greedy", "random", "all"] = "learned"
    """which policy to roll out (all: every one side by side, with the upper bound)"""
    endpoints: str | None = None
    """candidate endpoint sets: a JSON file [S][X][4] in metres (or {"sets": ...}: the predictor's
    --out, an optimal_endpoints.json), or "predictor" to fetch them from a live predictor
    (--connect, --run); then every set is ranked (Algorithm 2's last line) into
    optimal_endpoints.json (in --out, else beside the checkpoint, else beside FILE). Without it:
    --episodes random sets"""
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    """router endpoint(s) for --endpoints predictor"""
    run: str = "default"
    """run name (key prefix risnoma/<run>/) for --endpoints predictor"""
    episodes: int = 10
    """number of random endpoint sets when --endpoints is not given"""
    seed: int = 1234
    """seed of the random endpoint sets and of the random policy"""
    config: Annotated[
        Path | None, tyro.conf.arg(help_behavior_hint="(default: the checkpoint's room, else the defaults)")
    ] = None
    """TOML room configuration"""
    scheme: str | None = None
    """override the room's scheme"""
    json: bool = False
    """print the report as JSON instead of tables"""
    out: Path | None = None
    """folder for report.json, trajectories.json (every step) and the trajectory and rate figures (PNG)"""
    diagnose: bool = False
    """say where the learned rate is lost against rate-aware (needs --checkpoint): the learned moves
    with the planners' phases and powers, the planner's moves with the learned ones, QoS and
    refused moves, Q against the returns received by step of the episode"""


def main(argv: list[str]) -> int:
    """Entry point of `risnoma evaluate`."""
    from risnoma.bus.role.process import setup_process
    from risnoma.policy.room_config import RoomConfig

    cfg = tyro.cli(EvaluateConfig, args=argv, prog="risnoma evaluate")
    setup_process("evaluate", "0", 1)
    if cfg.diagnose and cfg.checkpoint is None:
        print("risnoma evaluate: --diagnose needs --checkpoint PATH", file=sys.stderr)
        return 2
    policies: tuple[str, ...] = POLICY_NAMES if cfg.policy == "all" else (cfg.policy,)
    if "learned" in policies and cfg.checkpoint is None:
        if cfg.policy == "all":
            policies = POLICY_NAMES[1:]
        else:
            print("risnoma evaluate: --policy learned needs --checkpoint PATH", file=sys.stderr)
            return 2
    sets: np.ndarray | None
    try:
        if cfg.config is not None:
            room = RoomConfig.from_toml(cfg.config)
        elif cfg.checkpoint is not None:
            room = room_of_checkpoint(cfg.checkpoint)
        else:
            room = RoomConfig()
        if cfg.scheme is not None:
            room = room.replace(scheme=cfg.scheme)
        if cfg.endpoints == "predictor":
            sets = fetch_predictor_endpoints(cfg.connect, cfg.run)
        else:
            sets = load_endpoint_file(cfg.endpoints) if cfg.endpoints else None
    except (OSError, ValueError, RuntimeError) as exc:
        print(f"risnoma evaluate: {exc}", file=sys.stderr)
        return 2
    console = Console(quiet=True) if cfg.json else Console()
    ranked: str | None = None
    rank_out: Path | None = None
    if sets is not None:  # every candidate ranked under the learned policy (else the one asked for)
        ranked = "learned" if "learned" in policies else policies[0]
        # where the ranking goes: --out, else beside the checkpoint (its run folder), else beside
        # the candidates file, else here
        if cfg.out is not None:
            rank_out = cfg.out
        elif cfg.checkpoint is not None:
            rank_out = Path(cfg.checkpoint).parent
        elif cfg.endpoints is not None and cfg.endpoints != "predictor":
            rank_out = Path(cfg.endpoints).parent
        else:
            rank_out = Path(".")
    try:
        summary = evaluate_run(
            cfg.checkpoint,
            room,
            episodes=cfg.episodes,
            seed=cfg.seed,
            out=cfg.out,
            policies=policies,
            sets=sets,
            console=console,
            per_episode=True,
            rank=ranked,
            rank_out=rank_out,
            source=cfg.endpoints or "",
            diagnose=cfg.diagnose,
        )
    except (OSError, ValueError) as exc:  # endpoint sets that break the room's rules, a network that does not fit
        print(f"risnoma evaluate: {exc}", file=sys.stderr)
        return 2
    if ranked is not None and rank_out is not None:  # set together
        from risnoma.learner.optimal import describe

        doc = summary["optimal"]
        summary["optimal"] = {k: doc[k] for k in ("rule", "policy", "chosen", "arrived_count", "candidates")}
        console.print(describe(doc))
        console.print(f"ranking of every candidate: {rank_out / 'optimal_endpoints.json'}")
    if cfg.json:
        print(json.dumps(summary, indent=2))
    return 0


def fetch_predictor_endpoints(connect: tuple[str, ...], run: str, timeout_s: float = 10.0) -> np.ndarray:
    """The candidate sets a live predictor serves (a query of its endpoints key)."""
    from risnoma.bus.net.keys import Keys
    from risnoma.bus.net.session import BusConfig, open_session
    from risnoma.bus.wire.codec import BusDecodeError, decode
    from risnoma.bus.wire.messages import Endpoints

    key = Keys(run).endpoints()
    with open_session(BusConfig(connect=list(connect), run=run, connect_timeout_s=timeout_s)) as session:
        for reply in session.get(key, timeout=timeout_s):
            if reply.ok is not None:
                try:
                    msg = decode(reply.ok.payload.to_bytes(), expected=Endpoints, source=key)
                except BusDecodeError as exc:
                    raise ValueError(str(exc)) from None
                return np.asarray(msg.sets, dtype=np.float64)
    raise RuntimeError(f"no predictor answered on {key} within {timeout_s:.0f} s (is it up, and ready?)")
