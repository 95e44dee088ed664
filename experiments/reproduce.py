"""`risnoma reproduce`: every results figure of the paper from trained agents, in one command.

Plans the points of a profile (`--smoke` for the tests, `--quick`, `--full`; see `PROFILES`), runs
those not yet done (a point already in `<out>/points/` with the same spec is read back, so an
interrupted run resumes where it stopped), two one-core points at a time and each `risnoma up` run
alone (it uses both cores), then draws the figures and writes `<out>/REPORT.md`
(experiments/report.py).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from risnoma.deploy.forkserver import ForkServer
from risnoma.experiments.points import ORDERS, Point, as_dict, run_in_worker, run_point, worker_init
from risnoma.experiments.store import ALGOS, K_DEFAULT, SCHEMES, Store


@dataclass(frozen=True)
class Profile:
    """The budgets and points of one reproduction."""

    name: str
    prediction_n: tuple[int, ...]
    prediction_seeds: int
    generators: tuple[str, ...]
    candidates_flags: tuple[str, ...]
    """flags of the predictor fit whose candidate sets every point is evaluated on"""
    eval_sets: int
    seeds: tuple[int, ...]
    """training seeds of the convergence comparison (four algorithms at K = 20)"""
    frames: int
    """room steps per single-process training"""
    algo_elements: tuple[int, ...]
    """K values (besides 20) at which the four algorithms are trained once (seed 0)"""
    elements: tuple[int, ...]
    """K values of the planner tables and figures"""
    up_points: tuple[tuple[str, int], ...]
    """(scheme, K) trained by `risnoma up`"""
    up_budget: tuple[str, ...]
    up_actors: int = 2
    up_estimate_s: float = 240.0
    schemes: tuple[str, ...] = SCHEMES
    """schemes of the planner tables and figures (every one but in the smoke profile)"""
    prediction_arima: tuple[int, int, int] | None = None
    """a fixed ARIMA order (p, d, q) for the prediction points instead of the AIC search over the grid"""


PROFILES = {
    "smoke": Profile(
        "smoke",
        prediction_n=(20,),
        prediction_seeds=1,
        prediction_arima=(1, 0, 0),  # no order search: 0.6 s against 9.4 s
        generators=("drift",),
        candidates_flags=("--n", "20", "--epochs", "5", "--p", "1", "--d", "0", "--q", "0"),  # no ARIMA order search
        eval_sets=2,
        seeds=(0,),
        frames=1_500,
        algo_elements=(),
        elements=(10, 30),
        up_points=(("RIS-NOMA", 30),),
        up_budget=("--updates", "60", "--no-predictor"),
        up_actors=1,
        up_estimate_s=60,
        # the four schemes the path-length figure and the RIS gain read (planner points 22 -> 12)
        schemes=("RIS-NOMA", "RIS-OMA", "Without-RIS-NOMA", "Without-RIS-OMA"),
    ),
    "quick": Profile(
        "quick",
        prediction_n=(50, 70, 90),
        prediction_seeds=1,
        generators=("drift",),
        candidates_flags=(),
        eval_sets=10,
        seeds=(0,),
        frames=20_000,
        algo_elements=(),
        elements=(10, 30, 50),
        up_points=(("RIS-NOMA", 30), ("RIS-OMA", 30)),
        up_budget=("--minutes", "1.5"),
        up_estimate_s=150,
    ),
    "full": Profile(
        "full",
        prediction_n=(50, 60, 70, 80, 90, 100),
        prediction_seeds=5,
        generators=("drift", "uniform"),
        candidates_flags=(),
        eval_sets=30,
        seeds=(0, 1, 2, 3, 4),
        frames=100_000,
        algo_elements=(10, 30, 50),
        elements=(10, 20, 30, 40, 50),
        up_points=(
            ("RIS-NOMA", 10),
            ("RIS-NOMA", 20),
            ("RIS-NOMA", 30),
            ("RIS-NOMA", 40),
            ("RIS-NOMA", 50),
            ("RIS-OMA", 10),
            ("RIS-OMA", 30),
            ("RIS-OMA", 50),
            ("Without-RIS-NOMA", K_DEFAULT),
            ("Without-RIS-OMA", K_DEFAULT),
        ),
        up_budget=("--minutes", "3"),
        up_estimate_s=260,
    ),
}


# What the pool's fork server imports before it forks a worker: what a training, a planners'
# and a prediction point import (beside torch, tensordict and torchrl: risnoma.deploy.preload).
POOL_MODULES = (
    "risnoma.experiments.points",
    "risnoma.learner.train",
    "risnoma.learner.evaluate",
    "risnoma.learner.plots",
    "risnoma.predictor.report",
)

PointKind = Literal["candidates", "prediction", "train", "planners", "up"]


@dataclass
class ReproduceConfig:
    """Reproduce every results figure of the paper from trained agents: predictor RMSE, convergence
    of D3QN/double/dueling/DQN, sum-rate and path length vs K for the eight schemes, decoding orders,
    trajectories at K = 30; a PNG and the CSV/JSON of every point, and REPORT.md beside the paper's
    numbers. Resumable: a point already done is read back.
    Example: risnoma reproduce --quick --out runs/repro-quick   (make figures: the --full one)"""

    quick: Annotated[bool, tyro.conf.arg(help_behavior_hint="(the profile when none is given)")] = False
    """tiny budgets (under 20 minutes here): shows the pipeline works."""
    full: bool = False
    """the real reproduction (about 1.5-2 hours on a 2-core machine; `make figures`)."""
    smoke: bool = False
    """smaller still than --quick (a few minutes; what the tests run)."""
    out: Annotated[Path | None, tyro.conf.arg(help_behavior_hint="(default: runs/reproduce-<profile>)")] = None
    """output folder: points/, runs/, logs/, figures, REPORT.md."""
    seeds: Annotated[
        tuple[int, ...], tyro.conf.arg(help_behavior_hint="(default: the profile's; --full: 0 1 2 3 4)")
    ] = ()
    """training seeds of the convergence comparison."""
    jobs: int = 2
    """one-core points run at once (each `risnoma up` point runs alone: it uses every core)."""
    report_only: bool = False
    """draw the figures and REPORT.md from the points already done; run nothing."""
    only: Annotated[tuple[PointKind, ...], tyro.conf.arg(help_behavior_hint="(default: every kind)")] = ()
    """run only the points of these kinds (e.g. `--only up` to learn the `risnoma up` rows again first);
    the others are read back where done, and the report lists the rest as missing."""
    plan: bool = False
    """print the points of the profile (done or not) and their time estimate; run nothing."""


# Settings added after learned points were stored, with the value that leaves the behaviour as it
# was: at that value they stay out of the digest, so a new switch left off does not make every
# stored point stale (those points were learned without it, which is what its off value means).
NEW_SETTINGS_OFF: dict[tuple[str, str], Any] = {
    ("learner", "conv_channels"): (),
    ("learner", "lr_decay_updates"): 0,  # lr_final only acts with a decay: off with it
    ("learner", "lr_final"): 0.1,
}


def settings_digest(kind: str) -> str:
    """A short digest of the settings a learned point's result depends on beyond its params: for
    `up` the [room], [actor], [learner], [replay] and [learner_service] tables of deploy/local.toml,
    for `train` the single-process trainer's defaults (the same file's [learner] and [replay]) and
    [room]. It is part of the point's spec, so a point learned under other defaults (demonstrations
    switched on, another observation, say) is run again, not read back."""
    import dataclasses
    import hashlib

    from risnoma.bus.role.options import read_toml
    from risnoma.deploy.up_config import DEFAULT_CONFIG

    config = read_toml(DEFAULT_CONFIG)
    if kind == "up":
        doc: Any = {k: config.get(k, {}) for k in ("room", "actor", "learner", "replay", "learner_service")}
    else:
        from risnoma.learner.train import system_defaults

        doc = {
            k: v
            for k, v in dataclasses.asdict(system_defaults()).items()
            if k not in ("out", "frames", "seed", "config")
        }
        doc["room"] = config.get("room", {})
    for (table, key), off in NEW_SETTINGS_OFF.items():
        # compared as the digest reads them (JSON: a tuple and a list alike)
        if key in doc.get(table, {}) and json.dumps(doc[table][key]) == json.dumps(off):
            del doc[table][key]
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:12]


def plan_points(profile: Profile) -> list[Point]:
    """Every point of a profile, in the order they are run (candidates first: the others read them)."""
    e = profile.eval_sets
    pts = [Point("candidates", {"flags": list(profile.candidates_flags)}, estimate_s=40)]
    for g in profile.generators:
        for n in profile.prediction_n:
            pts.append(
                Point(
                    "prediction",
                    {
                        "generator": g,
                        "n": n,
                        "seeds": profile.prediction_seeds,
                        **({"arima": list(profile.prediction_arima)} if profile.prediction_arima else {}),
                    },
                    estimate_s=8.0 * profile.prediction_seeds * n / 70,
                )
            )
    # seconds per room step of the single-process trainer with the defaults (100k frames in 5.5-7 min,
    # two points at once on this 2-core machine, 2026-12-22)
    per_frame = 1 / 270
    train_settings, up_settings = settings_digest("train"), settings_digest("up")
    for algo in ALGOS if profile.name != "smoke" else ("d3qn", "dqn"):
        for seed in profile.seeds:
            pts.append(
                Point(
                    "train",
                    {
                        "algo": algo,
                        "scheme": "RIS-NOMA",
                        "elements": K_DEFAULT,
                        "seed": seed,
                        "frames": profile.frames,
                        "sets": e,
                        "settings": train_settings,
                    },
                    estimate_s=profile.frames * per_frame + 10,
                )
            )
        for k in profile.algo_elements:
            if k != K_DEFAULT:
                pts.append(
                    Point(
                        "train",
                        {
                            "algo": algo,
                            "scheme": "RIS-NOMA",
                            "elements": k,
                            "seed": 0,
                            "frames": profile.frames,
                            "sets": e,
                            "settings": train_settings,
                        },
                        estimate_s=profile.frames * per_frame + 10,
                    )
                )
    for scheme in profile.schemes:
        for k in profile.elements:
            pts.append(
                Point(
                    "planners",
                    {"scheme": scheme, "elements": k, "order": "optimal", "sets": e},
                    estimate_s=0.6 * e * (1 + k / 25),
                )
            )
    for order in ORDERS[1:]:
        for k in profile.elements:
            pts.append(
                Point(
                    "planners",
                    {"scheme": "RIS-NOMA", "elements": k, "order": order, "sets": e},
                    estimate_s=0.6 * e * (1 + k / 25),
                )
            )
    for scheme, k in profile.up_points:
        pts.append(
            Point(
                "up",
                {
                    "scheme": scheme,
                    "elements": k,
                    "actors": profile.up_actors,
                    "budget": list(profile.up_budget),
                    "sets": e,
                    "orders": scheme == "RIS-NOMA",
                    "settings": up_settings,
                },
                cores=2,
                estimate_s=profile.up_estimate_s,
            )
        )
    return pts


def _fmt_s(seconds: float) -> str:
    seconds = int(round(seconds))
    return (
        f"{seconds // 3600}h{seconds % 3600 // 60:02d}m" if seconds >= 3600 else f"{seconds // 60}m{seconds % 60:02d}s"
    )


def _result_line(record: dict[str, Any]) -> str:
    r = record["result"]
    if record["kind"] in ("train", "up"):
        return f"learned sum-rate {r['learned']['sum_rate']:.1f}, arrived {100 * r['learned']['arrived']:.0f}%"
    if record["kind"] == "planners":
        return f"rate-aware {r['rate-aware']['sum_rate']:.1f}, shortest {r['shortest']['sum_rate']:.1f}"
    if record["kind"] == "prediction":
        rmse = {m: r[m]["rmse"] for m in ("fusion_critic", "lstm", "arima")}
        return f"RMSE fusion {rmse['fusion_critic']:.4f}, LSTM {rmse['lstm']:.4f}, ARIMA {rmse['arima']:.4f}"
    return f"{r['sets']} candidate sets"


class Runner:
    """Runs the points not yet done, with a progress bar over their estimated time."""

    def __init__(self, out: Path, jobs: int, console: Console) -> None:
        self.out, self.jobs, self.console = out, max(1, jobs), console
        self.store = Store(out)
        self.failed: list[str] = []

    def run(self, points: list[Point], only: set[str] | None = None) -> None:
        """Run the points not yet done (of the kinds in `only`, when given; the candidates are
        run first wherever missing: every other point reads them)."""
        todo = [p for p in points if self.store.get(p) is None]
        done = len(points) - len(todo)
        if done:
            self.console.print(f"{done} of {len(points)} points already done in {self.store.dir}: read back")
        if only:
            left = [p for p in todo if p.kind not in only and p.kind != "candidates"]
            todo = [p for p in todo if p.kind in only or p.kind == "candidates"]
            if left:
                self.console.print(f"{len(left)} points of other kinds than {', '.join(sorted(only))} left for later")
        if not todo:
            return
        work = sum(p.estimate_s / (self.jobs if p.cores == 1 else 1) for p in todo)
        self.console.print(f"{len(todo)} points to run, about {_fmt_s(work)} on this machine")
        columns = (
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.fields[count]}"),
            TimeElapsedColumn(),
            TextColumn("left about"),
            TimeRemainingColumn(),
        )
        with Progress(*columns, console=self.console, transient=True) as progress:
            self.progress = progress
            self.task = progress.add_task("reproduce", total=work, count=f"0/{len(todo)}")
            self.n_todo, self.n_done = len(todo), 0
            first = [p for p in todo if p.kind == "candidates"]
            ones = sorted((p for p in todo if p.cores == 1 and p.kind != "candidates"), key=lambda p: -p.estimate_s)
            twos = [p for p in todo if p.cores > 1]
            for p in first:
                self._finish(p, *self._run_here(p))
            if first and self.failed:
                return  # every other point evaluates on the candidates
            self._run_pool(ones)
            for p in twos:
                self._finish(p, *self._run_here(p))

    def _run_here(self, p: Point) -> tuple[dict[str, Any] | None, str | None]:
        self.progress.update(self.task, description=p.id)
        try:
            return run_point(p, self.out), None
        except Exception as exc:
            return None, f"{type(exc).__name__}: {exc}"

    def _run_pool(self, points: list[Point]) -> None:
        if not points:
            return
        by_id = {p.id: p for p in points}
        # Workers stopped mid-training leave the semaphores their libraries made to multiprocessing's
        # resource tracker, which removes them and warns at exit; the removal is the point, not the warning.
        os.environ.setdefault("PYTHONWARNINGS", "ignore::UserWarning:multiprocessing.resource_tracker")
        # The workers are forked from one server that has imported torch and the points' modules
        # (as `up`'s roles are): each worker skips its own ~5 s of imports.
        # It keeps SIGTERM at its default: `Pool.terminate` then stops a worker at any moment.
        forks, pool = ForkServer(ignore_sigterm=False), None
        try:
            forks.start(list(POOL_MODULES), title="risnoma reproduce fork-server")
            pool = multiprocessing.get_context("forkserver").Pool(self.jobs, initializer=worker_init)
            self.progress.update(self.task, description=f"{len(points)} one-core points, {self.jobs} at a time")
            for pid, record, error in pool.imap_unordered(run_in_worker, [(as_dict(p), str(self.out)) for p in points]):
                self._finish(by_id[pid], record, error)
            pool.close()
        except BaseException:
            if pool is not None:
                pool.terminate()
            raise
        finally:
            if pool is not None:
                pool.join()
            forks.close()

    def _finish(self, p: Point, record: dict[str, Any] | None, error: str | None) -> None:
        self.n_done += 1
        self.progress.update(
            self.task, advance=p.estimate_s / (self.jobs if p.cores == 1 else 1), count=f"{self.n_done}/{self.n_todo}"
        )
        if record is None:
            self.failed.append(p.id)
            self.console.print(f"[red]FAILED[/] {p.id}: {error} (log: {self.out / 'logs' / (p.id + '.log')})")
            return
        self.store.put(record)
        self.console.print(f"[{self.n_done}/{self.n_todo}] {p.id}: {_result_line(record)} ({_fmt_s(record['wall_s'])})")


def _profile(cfg: ReproduceConfig) -> Profile:
    chosen = [name for name in ("smoke", "quick", "full") if getattr(cfg, name)]
    if len(chosen) > 1:
        raise ValueError(f"choose one of --smoke, --quick, --full (got {', '.join('--' + c for c in chosen)})")
    profile = PROFILES[chosen[0] if chosen else "quick"]
    if cfg.seeds:
        if len(set(cfg.seeds)) != len(cfg.seeds) or min(cfg.seeds) < 0:
            raise ValueError(f"--seeds must be distinct non-negative integers, got {list(cfg.seeds)}")
        profile = replace(profile, seeds=tuple(cfg.seeds))
    return profile


def main(argv: list[str]) -> int:
    """Entry point of `risnoma reproduce ...`."""
    cfg = tyro.cli(ReproduceConfig, args=argv, prog="risnoma reproduce")
    try:
        profile = _profile(cfg)
        if cfg.jobs < 1:
            raise ValueError(f"--jobs must be at least 1, got {cfg.jobs}")
    except ValueError as exc:
        print(f"risnoma reproduce: {exc}", file=sys.stderr)
        return 2
    from risnoma.predictor.threads import limit_threads

    limit_threads(1)
    out = cfg.out or Path("runs") / f"reproduce-{profile.name}"
    out.mkdir(parents=True, exist_ok=True)
    console = Console(soft_wrap=True)  # a log file gets whole lines
    points = plan_points(profile)
    store = Store(out)
    if cfg.plan:
        for p in points:
            state = "done" if store.get(p) else f"~{_fmt_s(p.estimate_s)}"
            console.print(f"{p.id:<70} {state}")
        return 0
    (out / "profile.json").write_text(
        json.dumps({"profile": profile.__dict__, "points": [p.id for p in points]}, indent=1, default=list)
    )

    def stop(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    started = time.monotonic()
    runner = Runner(out, cfg.jobs, console)
    try:
        if not cfg.report_only:
            runner.run(points, only=set(cfg.only))
    except KeyboardInterrupt:
        console.print(f"stopped; the points done so far are kept in {store.dir}: run the same command to go on")
        return 130
    from risnoma.experiments.report import write_report

    report = write_report(out, profile, points, console)
    console.print(f"wrote {report} ({_fmt_s(time.monotonic() - started)} this time)")
    if runner.failed:
        console.print(
            f"[red]{len(runner.failed)} point(s) failed[/]: {', '.join(runner.failed)}; "
            f"their logs are in {out / 'logs'}; run the same command again to retry them"
        )
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
