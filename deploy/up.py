"""`risnoma up`: the whole system on this machine, watched, and summarised at the end.

Starts router, recorder (with `--capture`), replay, learner, predictor and N actors as separate
processes, in the order that loses nothing (each waits for the liveliness token of what it
sends to), counts the budget from when every actor is producing (so `--updates U` means U
updates with every actor contributing, however slowly a busy machine starts them), shows one
live view, restarts a crashed role with back-off, stops everything in order at the end of the
budget or on Ctrl-C, and writes `summary.json` in the run folder. The roles that compute with
torch are forked from one fork server that imported their modules once (`deploy.forkserver`;
`--no-fork`: each its own interpreter).
"""

from __future__ import annotations

import json
import logging
import shlex
import sys
import threading
import time
from pathlib import Path
from typing import Any

import tyro

from risnoma.bus.net.keys import Keys, start_order, waited_for
from risnoma.bus.net.secure import identity_files
from risnoma.bus.net.session import BusConfig, BusConnectError, BusSecurity, open_session
from risnoma.bus.role.core import Every
from risnoma.bus.role.options import read_status, read_toml
from risnoma.bus.role.process import STOP_DEADLINE_S, STOP_GRACE_S, setup_process
from risnoma.deploy.cli import COMMANDS
from risnoma.deploy.fleet import Fleet
from risnoma.deploy.forkserver import ForkServer
from risnoma.deploy.run_files import rank_candidates, write_run_record
from risnoma.deploy.snapshot import ChildState, Guest, RunSnapshot
from risnoma.deploy.summary import build_summary, print_summary
from risnoma.deploy.supervisor import Child, Supervisor
from risnoma.deploy.up_config import UpConfig, check_tables
from risnoma.deploy.view import LiveView

log = logging.getLogger("risnoma.up")
FORKED_ROLES = ("replay", "learner", "actor", "predictor")  # the roles that import torch


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Up:
    """One run of the system."""

    def __init__(self, cfg: UpConfig) -> None:
        self.cfg = cfg
        check_tables(cfg.config)  # a bad file or value fails here, naming it, before anything starts
        planned = read_toml(cfg.config).get("actor", {}).get("max_actors")
        # The Ape-X schedule spans [actor] max_actors ids; more actors than that widen it for this run.
        self.actor_flags = (
            ["--max-actors", str(cfg.actors)] if isinstance(planned, int) and cfg.actors > planned else []
        )
        self.run = cfg.run or time.strftime("up-%Y%m%d-%H%M%S")
        self.out = cfg.out or Path("runs") / self.run
        self.port = cfg.port or _free_port()
        self.endpoint = self._endpoint(cfg.router_host or "127.0.0.1")
        self.launcher: Any = None  # deploy.ray_placement.RayLauncher with --ray
        self.forks: ForkServer | None = None  # what forks the torch roles (not with --ray or --no-fork)
        if cfg.ray:  # roles run elsewhere: every path they are given must mean the same there
            self.out = self.out.resolve()
            cfg.config = Path(cfg.config).resolve()
        if cfg.secure:  # a missing folder or certificate fails here, before anything starts
            cfg.secure = Path(cfg.secure).resolve()
            for identity in ("router", "observer", *self.roles()):
                identity_files(cfg.secure, identity)
        self.security = BusSecurity(secure=str(cfg.secure) if cfg.secure else None)
        self.keys = Keys(self.run)
        self.status_dir = self.out / "status"
        self.sup = Supervisor(self.status_dir)
        self.started = time.monotonic()
        self.launched = self.started
        self.startup_s = 0.0
        self.at_budget_start: dict[str, int] = {}
        self.at_budget_end: dict[str, int] = {}
        self.budget_s = 0.0
        self.replay_queue_max = 0
        self.backlog_at_stop = 0
        self.interrupted = threading.Event()  # the stop signal, so that start-up waits give way to Ctrl-C
        self.fleet: Fleet | None = None
        self.bus_view: tuple[tuple[Guest, ...], dict[str, tuple[str, ...]]] = ((), {})
        self.pss: dict[str, float] = {}  # child name -> peak PSS (MB), sampled every few seconds

    # ---- starting -----------------------------------------------------------------------
    def _endpoint(self, host: str) -> str:
        return f"{'tls' if self.cfg.secure else 'tcp'}/{host}:{self.port}"

    def _secure(self) -> list[str]:
        return ["--secure", str(self.cfg.secure)] if self.cfg.secure else []

    def _common(self, ident: str) -> list[str]:
        return [
            "--config",
            str(self.cfg.config),
            "--connect",
            self.endpoint,
            "--run",
            self.run,
            "--id",
            ident,
            *self._secure(),
        ]

    def _wait_alive(self, session, role: str, ident: str, child: Child) -> None:
        deadline = time.monotonic() + self.cfg.startup_timeout_s
        while time.monotonic() < deadline:
            self._check_interrupted()
            if not child.alive():
                raise RuntimeError(
                    f"{child.name} exited with {child.proc.returncode if child.proc else '?'} "
                    f"while starting; see {self.out / 'logs' / (child.name + '.log')}"
                )
            replies = list(session.liveliness().get(self.keys.alive(role, ident), timeout=1.0))
            if any(r.ok is not None for r in replies):
                return
            time.sleep(0.2)
        raise RuntimeError(f"{child.name} did not come up within {self.cfg.startup_timeout_s:.0f} s")

    def roles(self) -> list[str]:
        """The roles of this run (the router aside)."""
        return (
            ["replay", "learner", "actor"] + ["recorder"] * bool(self.cfg.capture) + ["predictor"] * self.cfg.predictor
        )

    def _children(self, role: str) -> list[Child]:
        """The processes of one role, with their command lines."""
        logs, cfg = self.out / "logs", self.cfg
        if role == "recorder":
            argv = ["--connect", self.endpoint, "--run", self.run, "--out", str(cfg.capture), *self._secure()]
            if cfg.capture_exclude:
                argv += ["--exclude", *cfg.capture_exclude]
            return [Child("recorder", "0", argv, logs, status=False, command="record")]
        if role == "replay":
            return [
                Child(
                    "replay",
                    "0",
                    [*self._common("0"), "--checkpoint-dir", str(self.out / "replay")],
                    logs,
                    launcher=self.launcher,
                    forks=self.forks,
                )
            ]
        if role == "learner":
            return [
                Child(
                    "learner",
                    "0",
                    [*self._common("0"), "--out", str(self.out)],
                    logs,
                    launcher=self.launcher,
                    forks=self.forks,
                )
            ]
        if role == "predictor":
            argv = [*self._common("0"), "--out", str(self.out / "endpoints.json"), *shlex.split(cfg.predictor_flags)]
            return [Child("predictor", "0", argv, logs, status=False, launcher=self.launcher, forks=self.forks)]
        actors = []
        for i in range(cfg.actors):
            argv = [*self._common(str(i)), *self.actor_flags] + (["--envs", str(cfg.envs)] if cfg.envs else [])
            actors.append(
                Child(
                    "actor",
                    str(i),
                    argv,
                    logs,
                    nice=cfg.actor_nice,
                    idle=cfg.actor_idle,
                    launcher=self.launcher,
                    forks=self.forks,
                )
            )
        return actors

    def start(self, session) -> None:
        """Start the roles in the key table's order (`bus.net.keys.start_order`): a layer starts once
        every role a later one needs is alive (its liveliness token), and the budget waits for
        every actor's first batch."""
        roles = self.roles()
        needed = waited_for(roles)
        for layer in start_order(roles):
            started = [self.sup.add(child) for role in layer for child in self._children(role)]
            for child in started:
                if child.role in needed:
                    self._wait_alive(session, child.role, child.ident, child)
        self._wait_producing(self.sup.by_role("actor"))

    def _check_interrupted(self) -> None:
        if self.interrupted.is_set():
            raise RuntimeError("interrupted while starting; stopping what was started")

    def _wait_producing(self, actors: list[Child]) -> None:
        """Wait until every actor has published its first transition batch."""
        deadline = time.monotonic() + self.cfg.startup_timeout_s
        waiting = list(actors)
        while waiting:
            self._check_interrupted()
            for child in list(waiting):
                doc = read_status(child.status_path(self.status_dir)) or {}
                if doc.get("counters", {}).get("sent_batches", 0) > 0:
                    waiting.remove(child)  # producing: what happens to it later is the supervisor's
                elif not child.alive():
                    raise RuntimeError(
                        f"{child.name} exited with {child.proc.returncode if child.proc else '?'} "
                        f"while starting; see {self.out / 'logs' / (child.name + '.log')}"
                    )
            if waiting and time.monotonic() > deadline:
                raise RuntimeError(
                    f"{', '.join(c.name for c in waiting)} sent nothing within "
                    f"{self.cfg.startup_timeout_s:.0f} s; see {self.out / 'logs'}"
                )
            time.sleep(0.2)

    # ---- running ------------------------------------------------------------------------
    def statuses(self) -> dict[str, list[dict]]:
        """Every status file, by child name, oldest incarnation first."""
        out: dict[str, list[dict]] = {}
        for c in self.sup.children:
            if c.launcher is not None and c.proc is not None:
                c.proc.poll()  # a placed role's status file and log are copied back here (at most once a second)
            out[c.name] = c.statuses(self.status_dir)
        return out

    def snapshot(self) -> RunSnapshot:
        """The run as plain data, for the live view and the summary."""
        st = self.statuses()
        now = time.monotonic()
        children = tuple(
            ChildState(
                name=c.name,
                role=c.role,
                ident=c.ident,
                pid=c.proc.pid if c.proc else None,
                alive=c.alive(),
                returncode=c.proc.returncode if c.proc else None,
                restart_in_s=max(0.0, c.restart_at - now) if c.restart_at is not None else None,
                restarts=c.restarts,
                crashes=tuple(c.crashes),
                log_path=c.log_path,
                stop=c.stop_record,
                node=c.node,
                docs=tuple(st.get(c.name, [])),
            )
            for c in self.sup.children
        )
        budget = f"{self.cfg.updates} updates" if self.cfg.updates else f"{self.cfg.minutes:g} min"
        if self.fleet is not None:  # what the bus shows (kept once the session is closed)
            members = self.fleet.members()
            own = {(c.role, c.ident) for c in self.sup.children}
            self.bus_view = (
                tuple(Guest(m.role, m.ident, m.alive, m.metrics) for m in members if (m.role, m.ident) not in own),
                {role: tuple(self.fleet.ever(role)) for role in {m.role for m in members}},
            )
        guests, joined = self.bus_view
        return RunSnapshot(
            run=self.run,
            out=self.out,
            capture=self.cfg.capture,
            budget=budget,
            elapsed_s=now - self.started,
            children=children,
            events=tuple(self.sup.events),
            problems=tuple(self.sup.problems()),
            budget_s=self.budget_s,
            at_budget_start=dict(self.at_budget_start),
            at_budget_end=dict(self.at_budget_end),
            replay_queue_max=self.replay_queue_max,
            backlog_at_stop=self.backlog_at_stop,
            guests=guests,
            joined=joined,
            pss_mb={k: round(v, 1) for k, v in self.pss.items()},
            startup_s=self.startup_s,
        )

    def progress(self) -> dict[str, int]:
        """What the status files say now (up to half a second old): learner updates, transitions
        sent (every actor incarnation) and received, env steps, and the replay's queue of
        received but unhandled messages."""
        st = self.statuses()
        actor_docs = [doc["counters"] for n, docs in st.items() if n.startswith("actor-") for doc in docs]

        def newest(name: str) -> dict:
            return (st.get(name) or [{}])[-1].get("counters", {})

        replay = newest("replay-0")
        return {
            "updates": int(newest("learner-0").get("updates", 0)),
            "sent": sum(c.get("sent_transitions", 0) for c in actor_docs),
            "received": int(replay.get("inserts", 0)),
            "env_steps": sum(c.get("env_steps", 0) for c in actor_docs),
            "replay_queue": int(replay.get("backlog", 0)),
        }

    def budget_reached(self, now: dict[str, int]) -> bool:
        if self.cfg.updates:
            return now["updates"] - self.at_budget_start["updates"] >= self.cfg.updates
        return time.monotonic() - self.started >= self.cfg.minutes * 60

    def wait_for_replay_to_drain(self, timeout_s: float = 20.0) -> None:
        """After the actors stop: wait until the replay has taken in everything they sent."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            now = self.progress()
            if now["received"] >= now["sent"]:
                return
            time.sleep(0.25)
        log.warning("the replay did not take in every sent transition within %.0f s", timeout_s)

    def stop(self) -> None:
        self.at_budget_end = self.progress()
        self.budget_s = time.monotonic() - self.started
        # sent - received by the status files, which lag by up to half a second
        self.backlog_at_stop = max(0, self.at_budget_end["sent"] - self.at_budget_end["received"])
        for layer in reversed(start_order(self.roles())):  # publishers before what they publish to
            self._stop(layer)
            if "actor" in layer:
                self.wait_for_replay_to_drain()

    def _stop(self, roles: list[str]) -> None:
        """One SIGTERM to each child of `roles`; SIGKILL only past its stop deadline and a grace."""
        self.sup.stop(roles, timeout_s=max(STOP_DEADLINE_S[r] for r in roles) + STOP_GRACE_S)

    def write_run_record(self) -> None:
        """`run.json` in the run folder (`deploy.run_files.write_run_record`)."""
        write_run_record(self.out, self.run, self.cfg, self.endpoint, self.launcher)

    def main(self, stop) -> int:
        self.interrupted = stop
        logging.getLogger().setLevel(logging.WARNING)
        self.out.mkdir(parents=True, exist_ok=True)
        if self.cfg.ray:
            from risnoma.deploy.ray_placement import RayLauncher

            try:
                self.launcher = RayLauncher(
                    self.cfg.ray, self.run, self.cfg.ray_actor_resource, home_ip=self.cfg.router_host
                )
            except Exception as exc:  # no Ray, no cluster at that address, a missing resource
                print(f"risnoma up: --ray {self.cfg.ray}: {exc}", file=sys.stderr)
                return 1
            self.endpoint = self._endpoint(self.cfg.router_host or self.launcher.node_ip)
        self.write_run_record()
        if self.cfg.fork and self.launcher is None:  # its imports run while the router starts
            self.forks = ForkServer()
            self.forks.start(
                [COMMANDS[role][0].partition(":")[0] for role in dict.fromkeys(self.roles()) if role in FORKED_ROLES],
                title=f"risnoma fork-server --run {self.run}",
            )
        router = self.sup.add(
            Child(
                "router", "0", ["--listen", self.endpoint, *self._secure()], self.out / "logs", threads=0, status=False
            )
        )
        view = LiveView(self.snapshot, enabled=self.cfg.view)
        try:
            session = open_session(
                BusConfig(
                    connect=[self.endpoint],
                    run=self.run,
                    security=self.security,
                    connect_timeout_s=self.cfg.startup_timeout_s,
                ),
                "observer",
            )
        except BusConnectError as exc:
            print(f"risnoma up: the router did not start: {exc}", file=sys.stderr)
            router.stop(STOP_DEADLINE_S["router"] + STOP_GRACE_S)
            return 1
        code, finished = 0, False
        try:
            with session:
                self.fleet = Fleet(session, self.keys)
                with view.starting():
                    self.start(session)
                self.started = time.monotonic()  # the budget counts from when everything is up
                self.startup_s = self.started - self.launched
                self.at_budget_start = self.progress()
                memory = Every(5.0, now=0.0)
                with view.live():
                    while not stop.is_set():
                        if memory.due():
                            self.sup.sample_memory(self.pss, self.forks)
                        now = self.progress()
                        self.replay_queue_max = max(self.replay_queue_max, now["replay_queue"])
                        if self.budget_reached(now):
                            break
                        self.sup.poll()
                        view.refresh()
                        stop.wait(0.5)
                with view.stopping():
                    self.stop()
                self.snapshot()  # the bus's last view, for the summary
                self.fleet.close()
                self.fleet = None
            finished = True
        except RuntimeError as exc:
            print(f"risnoma up: {exc}", file=sys.stderr)
            code = 1
        finally:  # whatever is still running (after an error): every role, then the router
            others = sorted({c.role for c in self.sup.children} - {"router"})
            if others:
                self._stop(others)
            self._stop(["router"])
            if self.launcher is not None:
                self.launcher.close()
            if self.forks is not None and not finished:  # else it forks the ranking first
                self.forks.close()
        try:  # forked from the fork server, which has torch loaded already: then the server goes
            optimal = rank_candidates(self.out, self.cfg.predictor, self.forks) if code == 0 else None
        finally:
            if self.forks is not None:
                self.forks.close()
        summary = build_summary(self.snapshot(), failed_start=code != 0, optimal=optimal)
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2))
        print_summary(summary, self.out)
        if code == 0 and not summary["ok"]:
            code = 1  # a restarted role or an unclean stop makes a failed run
        return code


def main(argv: list[str]) -> int:
    """`risnoma up [--config deploy/local.toml] [--actors N] [--updates U | --minutes T] ...`."""
    cfg = tyro.cli(UpConfig, args=argv, prog="risnoma up")
    stop = setup_process("up", "0", threads=0)
    try:
        return Up(cfg).main(stop)
    except ValueError as exc:
        print(f"risnoma up: {exc}", file=sys.stderr)
        return 2
