"""`risnoma train`: collector, prioritized replay and the D3QN learner in one
process. The single-machine reference the distributed system is measured against.

Loop: the torchrl collector steps `envs` rooms `steps_per_batch` times with epsilon-greedy over
the masked network; the transitions go into the prioritized buffer; after `warmup_frames`,
`updates_per_batch` updates follow each batch (sample, `Learner.update`, priorities written
back, beta annealed). Metrics go to `<out>/metrics.csv` and `<out>/episodes.csv`; a checkpoint to
`<out>/checkpoint` every `checkpoint_minutes` and at the end; then the learned policy is
evaluated against the baselines on fixed endpoints. Rooms draw their endpoints uniformly in the
bands, or (`--endpoints FILE`) from the candidate sets in FILE, as the actors do from the predictor's.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import torch
import tyro

from risnoma.bus.role.options import from_table, read_toml
from risnoma.bus.wire.transition import DEMO_KEY, STEP_FIELDS, as_transitions
from risnoma.learner.checkpoint import (
    learner_config_from_state,
    load_checkpoint,
    read_state,
    save_checkpoint,
    write_snapshot,
)
from risnoma.learner.loss import Learner
from risnoma.learner.metrics import CsvLog, EpisodeTracker, close_loggers, log_scalars, tensorboard_logger
from risnoma.learner.progress import TrainProgress
from risnoma.policy.config import DEMO_ALLOCATIONS, DemoAllocation, ExploreMode, LearnerConfig, check_choice
from risnoma.policy.network import make_explore_policy
from risnoma.policy.nstep import NStepReturns
from risnoma.replay.buffer import make_buffer
from risnoma.replay.config import ReplayConfig

if TYPE_CHECKING:  # the simulator is imported lazily: `risnoma train --help` stays fast
    import numpy as np

    from risnoma.policy.room_config import RoomConfig

log = logging.getLogger("risnoma.learner")

DEFAULT_FRAMES = 100_000
METRIC_FIELDS = [
    "time_s",
    "frames",
    "episodes",
    "updates",
    "eps",
    "beta",
    "loss",
    "td_abs",
    "grad_norm",
    "margin_loss",
    "reward_loss",
    "recent_return",
    "recent_sum_rate",
    "frames_per_s",
    "updates_per_s",
]
EPISODE_FIELDS = ["episode", "frames", "return", "sum_rate", "steps", "refused", "qos_violations", "arrived"]
# The metrics.csv columns that are also TensorBoard scalars (<out>/tensorboard/train/, by update count)
CURVE_FIELDS = [
    "loss",
    "td_abs",
    "grad_norm",
    "margin_loss",
    "reward_loss",
    "eps",
    "beta",
    "recent_return",
    "recent_sum_rate",
    "frames_per_s",
    "updates_per_s",
]
# The final evaluation of the learned policy, TensorBoard scalars at the last update count: name -> its mean's key
EVAL_FIELDS = {"eval_sum_rate": "sum_rate", "eval_return": "episode_return", "eval_arrived": "arrived"}


@dataclass
class TrainConfig:
    """Train D3QN in one process: rooms, prioritized buffer and learner, then evaluation beside the
    baselines. Example: risnoma train --frames 140000 --out runs/single (the distributed system: risnoma up)."""

    single_process: bool = True
    """kept for old command lines: `risnoma train` is always the one-process trainer (the
    distributed one is `risnoma up`)"""
    learner: Annotated[LearnerConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=LearnerConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    """the prioritized buffer, as the replay service's ([replay] table; --replay.batch-size, ...)"""
    scheme: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(default: the config file's)")] = None
    """room scheme (RIS-NOMA, RIS-OMA, Without-RIS-NOMA, ...)"""
    frames: Annotated[
        int | None, tyro.conf.arg(help_behavior_hint="(default: 100000 when --episodes is not given)")
    ] = None
    """stop after this many room steps in total"""
    episodes: int | None = None
    """stop after this many finished episodes"""
    envs: int = 16
    """rooms stepped together by the collector"""
    seed: int = 0
    """seed of the network, the rooms and the buffer"""
    out: Path = Path("runs/single")
    """run folder: metrics CSVs (and TensorBoard event files, with risnoma[tensorboard]), checkpoint, evaluation"""
    resume: Path | None = None
    """continue from this checkpoint folder (network, optimiser, counters; the buffer starts empty)"""
    config: Path | None = None
    """the system configuration TOML: its [room], [learner] and [replay] tables (the packaged
    deploy/local.toml is the one `risnoma up` and `make run` train with)"""
    threads: int = 1
    """torch threads of this process"""
    steps_per_batch: int = 4
    """collector steps per room between update rounds"""
    updates_per_batch: int = 8
    """gradient updates after each collector batch"""
    warmup_frames: int = 2_000
    """room steps collected before the first update"""
    eps_start: float = 1.0
    """exploration rate at the start"""
    eps_end: float = 0.05
    """exploration rate after the annealing"""
    explore_fraction: float = 0.4
    """share of the planned frames over which eps anneals (beta anneals over all of them)"""
    explore: ExploreMode = "branch"
    """epsilon-greedy over the whole joint action (joint) or over each branch on its own (branch)"""
    endpoints: Annotated[
        Path | None, tyro.conf.arg(help_behavior_hint="(default: endpoints drawn uniformly in the bands)")
    ] = None
    """train on the candidate endpoint sets in this JSON file (the predictor's {"sets": [S][X][4]} in
    metres, or a plain list)"""
    uniform_share: float = 0.0
    """with --endpoints: the share of episodes that draw uniform endpoints all the same (a mix)"""
    demo_envs: int = 4
    """rooms beside --envs that the rate-aware planner steps, their transitions flagged as
    demonstrations (for --demo-weight, DQfD's margin loss), as the actors' `demo_envs`; 0: none"""
    demo_allocation: DemoAllocation = "strongest"
    """how the demonstrating planner picks phases and powers, as the actors' `demo_allocation`
    (deploy/local.toml's; "search": the allocator's best)"""
    checkpoint_minutes: float = 3.0
    """minutes between checkpoints (one is always written at the end)"""
    snapshot_every_s: float = 0.0
    """write the online and target networks to <out>/snapshots/ this often (0: never), for bench/time_to_target.py"""
    eval_episodes: int = 10
    """episodes per policy of the final evaluation (0 skips it)"""
    eval_seed: int = 1234
    """seed of the final evaluation's endpoint sets"""
    progress: bool = True
    """show a progress bar"""

    def __post_init__(self) -> None:
        if not 0.0 <= self.uniform_share <= 1.0:
            raise ValueError(f"uniform_share must lie in [0, 1], got {self.uniform_share}")
        if self.demo_envs < 0:
            raise ValueError(f"demo_envs must be >= 0, got {self.demo_envs}")
        check_choice("demo_allocation", self.demo_allocation, DEMO_ALLOCATIONS)


class EndpointsFileError(ValueError):
    """The --endpoints file is unreadable or holds sets that do not fit the room (the message names the file)."""


def _load_endpoints(path: Path) -> np.ndarray:
    """The endpoint sets of `path` (`learner.evaluate.load_endpoint_file`); errors name the file."""
    from risnoma.learner.evaluate import load_endpoint_file

    try:
        return load_endpoint_file(path)
    except OSError as exc:
        reason = exc.strerror or str(exc)
    except (ValueError, TypeError) as exc:  # not JSON, or not [S][X][4] numbers
        reason = str(exc).removeprefix(f"{path}: ")
    raise EndpointsFileError(f"--endpoints {path}: {reason}")


@dataclass
class TrainResult:
    """What a finished run leaves: the learner, the counters, the run folder."""

    learner: Learner
    counters: dict[str, int]
    out: Path
    recent_return: float
    recent_sum_rate: float


def planned_frames(cfg: TrainConfig, room: RoomConfig) -> int:
    """Frames the schedules anneal over: --frames, else an estimate from --episodes."""
    if cfg.frames is not None:
        return cfg.frames
    if cfg.episodes is not None:
        return cfg.episodes * 100  # about the default room's episode length
    return DEFAULT_FRAMES


def train(cfg: TrainConfig, room: RoomConfig, stop: threading.Event | None = None) -> TrainResult:
    """Run the single-process training loop on rooms of `room` (a `RoomConfig`)."""
    from torchrl.collectors import Collector

    from risnoma.actors.room import RoomEnv

    stop = stop or threading.Event()
    torch.set_num_threads(max(1, cfg.threads))
    frames_goal = cfg.frames if (cfg.frames is not None or cfg.episodes is not None) else DEFAULT_FRAMES
    planned = planned_frames(cfg, room)
    anneal = max(1, int(cfg.explore_fraction * planned))
    sets = _load_endpoints(cfg.endpoints) if cfg.endpoints is not None else None
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    counters = {"frames": 0, "episodes": 0, "updates": 0, "batches": 0}
    if cfg.resume is not None:
        learner, state = load_checkpoint(cfg.resume, cfg.learner)
        counters.update({k: int(v) for k, v in state["counters"].items() if k in counters})
        log.info("resumed from %s at %s", cfg.resume, counters)
    else:
        learner = Learner(cfg.learner, room.obs_dim, room.nvec, seed=cfg.seed, cells=room.cells)
    if (
        learner.nvec != tuple(room.nvec)
        or learner.obs_dim != room.obs_dim
        or (learner.cells is not None and learner.cells != room.cells)
    ):
        raise ValueError(
            f"network (obs {learner.obs_dim}, nvec {learner.nvec}, cells {learner.cells}) does not fit the room "
            f"(obs {room.obs_dim}, nvec {tuple(room.nvec)}, cells {room.cells})"
        )
    torch.manual_seed(cfg.seed + counters["frames"])
    env = RoomEnv(room, batch_size=[cfg.envs], seed=cfg.seed + counters["episodes"])
    if sets is not None:
        try:
            env.set_endpoints(sets)  # checked against the room: bands, obstacles, separation
        except ValueError as exc:
            raise EndpointsFileError(f"--endpoints {cfg.endpoints}: {exc}") from None
        env.uniform_share = cfg.uniform_share
        log.info("endpoints: %d candidate sets from %s (uniform share %g)", len(sets), cfg.endpoints, cfg.uniform_share)
    demos = None
    if cfg.demo_envs:
        from risnoma.actors.room.demos import DemoRooms

        demos = DemoRooms(
            room, cfg.demo_envs, cfg.seed + counters["episodes"], sets, cfg.uniform_share, cfg.demo_allocation
        )
    explore, egreedy = make_explore_policy(
        learner.policy, env.action_spec, cfg.eps_start, cfg.eps_end, anneal, mode=cfg.explore
    )
    buffer = make_buffer(cfg.replay, seed=cfg.seed + counters["updates"])
    nstep = NStepReturns(cfg.learner.n_steps, cfg.learner.gamma)  # n-step returns ([learner] n_steps)
    demo_nstep = NStepReturns(cfg.learner.n_steps, cfg.learner.gamma)
    collector = Collector(
        env,
        explore,
        frames_per_batch=cfg.envs * cfg.steps_per_batch,
        total_frames=-1,
        auto_register_policy_transforms=False,
    )
    tracker = EpisodeTracker(cfg.envs)
    metrics_csv, episodes_csv = CsvLog(out / "metrics.csv", METRIC_FIELDS), CsvLog(out / "episodes.csv", EPISODE_FIELDS)
    board = tensorboard_logger("train", out / "tensorboard")
    board_step = -1
    last_ckpt = last_log = last_snap = t0 = time.monotonic()
    frames0, updates0 = counters["frames"], counters["updates"]
    metrics: dict[str, float] = {}

    def done() -> bool:
        if stop.is_set():
            return True
        if cfg.episodes is not None and counters["episodes"] >= cfg.episodes:
            return True
        return frames_goal is not None and counters["frames"] >= frames_goal

    def write_metrics(row: dict) -> None:
        nonlocal board_step
        metrics_csv.write(row)
        if board is not None and counters["updates"] > board_step:  # one point per update count
            log_scalars(board, row, CURVE_FIELDS, step=counters["updates"])
            board_step = counters["updates"]

    def checkpoint() -> None:
        save_checkpoint(
            out / "checkpoint",
            learner,
            counters,
            room=room,
            extra={"seed": cfg.seed, "replay": dataclasses.asdict(cfg.replay)},
        )

    progress = TrainProgress(enabled=cfg.progress, frames=frames_goal, episodes=cfg.episodes)
    try:
        with progress:
            for batch in collector:
                for ep in tracker.update(batch):
                    counters["episodes"] += 1
                    episodes_csv.write({"episode": counters["episodes"], "frames": counters["frames"], **ep})
                # Only a transition's keys cross into the buffer (the collector also carries values,
                # ids...), in the dtypes the distributed replay stores them in (bus.wire.transition).
                # Step by step (time is the collector batch's last dimension) through the n-step window.
                steps = as_transitions(batch, STEP_FIELDS)
                ready = [r for t in range(steps.shape[-1]) if (r := nstep(steps[..., t])) is not None]
                if demos is not None:  # the planner's rooms as many steps, flagged (frames count the learner's rooms)
                    demo_batch = demos.transitions(cfg.steps_per_batch, demo_nstep)
                    if demo_batch is not None:
                        buffer.extend(demo_batch)
                    for r in ready:
                        r.set(DEMO_KEY, torch.zeros(r.shape, dtype=torch.bool))
                if ready:
                    buffer.extend(torch.cat(ready))
                counters["frames"] += batch.numel()
                counters["batches"] += 1
                egreedy.eps.fill_(
                    cfg.eps_end + (cfg.eps_start - cfg.eps_end) * max(0.0, 1 - counters["frames"] / anneal)
                )
                if len(buffer) >= max(cfg.warmup_frames, cfg.replay.batch_size):
                    buffer.sampler.beta = cfg.replay.beta_at(counters["frames"] / planned)
                    for _ in range(cfg.updates_per_batch):
                        sample = buffer.sample()
                        metrics = learner.update(sample)
                        buffer.update_priority(sample["index"], sample["priority"])
                    counters["updates"] = learner.updates
                elapsed = max(time.monotonic() - t0, 1e-9)
                row = {
                    "time_s": elapsed,
                    **counters,
                    "eps": float(egreedy.eps),
                    "beta": buffer.sampler.beta,
                    **metrics,
                    "recent_return": tracker.recent_mean("return"),
                    "recent_sum_rate": tracker.recent_mean("sum_rate"),
                    "frames_per_s": (counters["frames"] - frames0) / elapsed,
                    "updates_per_s": (counters["updates"] - updates0) / elapsed,
                }
                if counters["batches"] % 10 == 0:
                    write_metrics(row)
                progress.update(row)
                if time.monotonic() - last_log > 30:
                    last_log = time.monotonic()
                    log.info(
                        "%d frames, %d episodes, %d updates (%.0f upd/s), eps %.2f, recent sum-rate %.1f",
                        counters["frames"],
                        counters["episodes"],
                        counters["updates"],
                        row["updates_per_s"],
                        row["eps"],
                        row["recent_sum_rate"],
                    )
                if cfg.snapshot_every_s > 0 and time.monotonic() - last_snap >= cfg.snapshot_every_s:
                    write_snapshot(out, learner, {"time": time.time(), "frames": counters["frames"]})
                    last_snap = time.monotonic()
                if time.monotonic() - last_ckpt > 60 * cfg.checkpoint_minutes:
                    checkpoint()
                    last_ckpt = time.monotonic()
                if done():
                    write_metrics(row)
                    break
    finally:
        collector.shutdown()
        metrics_csv.close()
        episodes_csv.close()
        close_loggers([board] if board is not None else [])
    checkpoint()
    result = TrainResult(learner, dict(counters), out, tracker.recent_mean("return"), tracker.recent_mean("sum_rate"))
    log.info(
        "trained: %d frames, %d episodes, %d updates in %.0f s; recent return %.2f, sum-rate %.2f",
        counters["frames"],
        counters["episodes"],
        counters["updates"],
        time.monotonic() - t0,
        result.recent_return,
        result.recent_sum_rate,
    )
    return result


def _flag_value(argv: list[str], flag: str) -> str | None:
    """The value of `--flag VALUE` or `--flag=VALUE` in argv (the last one), else None."""
    value = None
    for i, arg in enumerate(argv):
        if arg.startswith(flag + "="):
            value = arg.split("=", 1)[1]
        elif arg == flag and i + 1 < len(argv):
            value = argv[i + 1]
    return value


def _defaults_from_file(argv: list[str]) -> TrainConfig:
    """Learner defaults from the checkpoint of --resume, else the [learner] and [replay] tables of
    --config (read as every role reads them, `bus.role.options`), so that flags still override them.
    Without --config, the system's own deploy/local.toml: `risnoma train` learns with the settings
    `risnoma up` does (the network, n-step returns...), measured side by side in bench/README.md."""
    resume, given = _flag_value(argv, "--resume"), _flag_value(argv, "--config")
    defaults = system_defaults(Path(given) if given is not None else None)
    if resume is not None:
        return dataclasses.replace(defaults, learner=learner_config_from_state(read_state(resume)))
    return defaults


def system_defaults(config: Path | None = None) -> TrainConfig:
    """What `risnoma train` learns with when no flag says otherwise: the [learner] and [replay]
    tables of `config` (default: the system's deploy/local.toml, as `risnoma up` reads them)."""
    from risnoma.deploy.up_config import DEFAULT_CONFIG

    config = config if config is not None else DEFAULT_CONFIG
    data = read_toml(config)
    return TrainConfig(
        learner=from_table(LearnerConfig, data.get("learner", {}), "learner"),
        replay=from_table(ReplayConfig, data.get("replay", {}), "replay"),
        config=config,
    )


def load_room(config: Path | None, scheme: str | None) -> RoomConfig:
    """The room of a run: the config file's (or the defaults), with --scheme applied."""
    from risnoma.policy.room_config import RoomConfig

    room = RoomConfig.from_toml(config) if config is not None else RoomConfig()
    return room.replace(scheme=scheme) if scheme is not None else room


def main(argv: list[str]) -> int:
    """Entry point of `risnoma train`."""
    from risnoma.bus.role.process import setup_process

    try:
        defaults = _defaults_from_file(argv)
    except (OSError, ValueError) as exc:  # ConfigFileError names the file and the field
        print(f"risnoma train: {exc}", file=sys.stderr)
        return 2
    cfg = tyro.cli(TrainConfig, args=argv, default=defaults, prog="risnoma train")
    stop = setup_process("train", "single", cfg.threads)
    try:
        room = load_room(cfg.config, cfg.scheme)
        cfg.learner.check_room(room.observation)
    except ValueError as exc:
        log.error("bad room configuration: %s", exc)
        return 2
    try:
        result = train(cfg, room, stop)
    except EndpointsFileError as exc:  # raised before the first step
        print(f"risnoma train: {exc}", file=sys.stderr)
        return 2
    if cfg.eval_episodes > 0 and not stop.is_set():
        from risnoma.learner.evaluate import evaluate_run

        summary = evaluate_run(
            result.out / "checkpoint", room, episodes=cfg.eval_episodes, seed=cfg.eval_seed, out=result.out / "eval"
        )
        board = tensorboard_logger("train", result.out / "tensorboard")
        if board is not None and "learned" in summary:
            mean = summary["learned"]["mean"]
            log_scalars(
                board,
                {name: mean[key] for name, key in EVAL_FIELDS.items()},
                EVAL_FIELDS,
                step=result.counters["updates"],
            )
            close_loggers([board])
    return 0
