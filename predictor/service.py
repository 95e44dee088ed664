"""`risnoma predictor`: fit (or load) the model and serve its candidate endpoint sets over Zenoh.

The service declares its liveliness token, fits the LSTM-ARIMA model in a worker thread (the
main thread keeps answering queries and publishing metrics meanwhile), snaps the N predicted
missions to the room, publishes one ``Endpoints`` message on ``keys.endpoints()`` and answers
every ``get`` on that key with the latest one. A request it cannot parse (a payload, an unknown
parameter, a bad ``sets=K``) gets an error reply naming the problem; so does a request that comes
before the model is ready. It stops on SIGINT/SIGTERM.

Like every role it takes ``--config FILE`` (the system TOML: ``[bus]`` and ``[bus.security]``
fill the bus settings, ``[predictor]`` (with ``[predictor.lstm]``, ``[predictor.arima]``) the
predictor's, ``[room]`` the room the candidates snap to), ``--id`` and the other common role
flags; flags override the file, and ``--room FILE`` overrides the ``[room]`` table. Exit status:
0 on a clean stop, 1 when the bus is unreachable or the fit fails, 2 on a bad configuration.

`risnoma up` runs it as ``risnoma predictor --config <file> --connect <router> --run <run> --id 0``
(``main(argv)``), or in-process as ``serve(Args(...), stop_event)``.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro
import zenoh

from risnoma.bus.net.keys import Keys
from risnoma.bus.net.session import open_session_or_log
from risnoma.bus.role.core import Every, Role
from risnoma.bus.role.options import RoleOptions, parse_role_args, room_table
from risnoma.bus.wire.codec import encode
from risnoma.bus.wire.messages import Endpoints
from risnoma.predictor.endpoints import make_endpoints
from risnoma.predictor.history import generate
from risnoma.predictor.model import ModelConfig, Predictor, fit
from risnoma.predictor.threads import limit_threads

log = logging.getLogger("predictor.service")
ROLE = "predictor"


@dataclass
class PredictorConfig(ModelConfig):
    """The predictor's settings (the `[predictor]` table; the model's own under it, e.g.
    `[predictor.lstm]`)."""

    generator: Literal["drift", "uniform"] = "drift"
    """history generator the model is fitted on (ignored with --model)."""
    n: int = 90
    """unit N: 6N missions of history, N candidate endpoint sets (ignored with --model)."""
    seed: int = 0
    """seed of the history and of the first LSTM attempt (ignored with --model)."""
    model: Path | None = None
    """load a saved model (PATH.safetensors + PATH.json) instead of fitting one."""
    save: Path | None = None
    """save the fitted model to PATH.safetensors + PATH.json."""
    metrics_every_s: float = 5.0
    """publish metrics this often, s."""
    out: Path | None = None
    """also write the candidate sets to this JSON file ({"sets": [S][X][4] metres, "report": ...}),
    what `risnoma evaluate --endpoints FILE` reads."""
    serve: bool = True
    """serve the candidates on the bus; --no-serve (with --out) fits, writes the file and exits, no bus needed."""

    def __post_init__(self) -> None:
        if self.n < 10:
            raise ValueError(f"n must be >= 10, got {self.n}")
        if not self.metrics_every_s > 0:
            raise ValueError(f"metrics_every_s must be > 0, got {self.metrics_every_s}")
        if self.model is not None:
            self.model = Path(self.model)
        if self.save is not None:
            self.save = Path(self.save)
        if self.out is not None:
            self.out = Path(self.out)
        if not self.serve and self.out is None:
            raise ValueError("--no-serve needs --out FILE (else the candidates go nowhere)")

    def model_config(self) -> ModelConfig:
        """The model's settings alone (what `fit` takes and a saved model records)."""
        return ModelConfig(**{f.name: getattr(self, f.name) for f in fields(ModelConfig)})


@dataclass
class Args(RoleOptions):
    """The LSTM-ARIMA endpoint predictor: fits, then serves candidate endpoint sets (RMSE table: `predictor report`).
    Example: risnoma predictor --config deploy/local.toml   (or: risnoma predictor --out cands.json --no-serve)"""

    room: Annotated[
        Path | None, tyro.conf.arg(help_behavior_hint="(default: the [room] table of --config, or the default room)")
    ] = None
    """room TOML ([room] table or top-level fields): the cells, bands, robots and separation candidates snap to."""
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    """the predictor's settings (the [predictor] table)."""


class _State:
    """What the main loop serves; written once by the fitting thread."""

    def __init__(self) -> None:
        self.payload: bytes | None = None
        self.message: Endpoints | None = None
        self.error: str | None = None
        self.ready = threading.Event()


def resolve_room(args: Args):
    """The room the candidates snap to: ``--room FILE``, else the ``[room]`` table of ``--config``
    (the default room without either); ValueError naming what is wrong."""
    from risnoma.policy.room_config import RoomConfig

    if args.room is not None:
        return RoomConfig.from_toml(args.room)
    return RoomConfig.from_dict(room_table(args.config))


def build_endpoints(model: Predictor, room_cfg) -> Endpoints:
    """Snap a model's candidates to a room and pack them with the model's report."""
    from risnoma.predictor.snap import snap_for_room

    if model.robots != room_cfg.robots:
        raise ValueError(f"the model predicts {model.robots} robots, the room has {room_cfg.robots}")
    sets = snap_for_room(model.candidates(), room_cfg)
    report = {**model.report(), "snapped": True, "cell": room_cfg.cell, "sets": len(sets)}
    return make_endpoints(sets, report)


def write_endpoints(msg: Endpoints, path: Path) -> None:
    """The candidate sets as JSON (written atomically): {"sets": [S][X][4] in metres, "report": {...}}."""
    import json
    import os

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({"sets": msg.sets, "report": msg.report}, indent=1))
    os.replace(tmp, path)


def _prepare(cfg: PredictorConfig, room_cfg, state: _State) -> None:
    """Fit or load, snap, encode; runs in a worker thread."""
    try:
        if cfg.model is not None:
            from risnoma.predictor.store import load

            model = load(cfg.model)
            log.info("loaded model %s (generator %s, N %d)", cfg.model, model.info.get("generator"), model.n)
        else:
            log.info("fitting on %s history, N=%d, seed %d", cfg.generator, cfg.n, cfg.seed)
            history = generate(
                cfg.generator,
                cfg.n,
                robots=room_cfg.robots,
                seed=cfg.seed,
                start_band=room_cfg.start_band,
                goal_band=room_cfg.goal_band,
            )
            model = fit(history, cfg.model_config(), seed=cfg.seed, generator=cfg.generator, progress=log.info)
        if cfg.save is not None:
            from risnoma.predictor.store import save

            paths = save(model, cfg.save)
            log.info("model saved to %s", ", ".join(map(str, paths)))
        msg = build_endpoints(model, room_cfg)
        if cfg.out is not None:
            write_endpoints(msg, cfg.out)
            log.info("candidate sets written to %s", cfg.out)
        state.message, state.payload = msg, encode(msg)
        m = msg.report["metrics"]
        log.info(
            "ready: %d sets; test RMSE lstm %.4f arima %.4f fusion %.4f (I %.3f, accepted %s) in %.1f s",
            len(msg.sets),
            m["lstm"]["rmse"],
            m["arima"]["rmse"],
            m["fusion_critic"]["rmse"],
            msg.report["indicator"],
            msg.report["accepted"],
            msg.report.get("train_s", 0.0),
        )
    except Exception as exc:  # noqa: BLE001  (any failure of the fit is reported, not raised in a thread)
        state.error = f"{type(exc).__name__}: {exc}"
        log.error("predictor failed: %s", state.error)
    finally:
        state.ready.set()


def parse_request(query: zenoh.Query, total: int) -> int:
    """How many sets a ``get`` asks for (``sets=K``, default all); ValueError naming what is wrong."""
    payload = query.payload
    if payload is not None and len(payload.to_bytes()) > 0:
        raise ValueError("the endpoints queryable takes no payload")
    # zenoh 1.10's stub says Parameters.__iter__ returns a list; it iterates (key, value) pairs
    params = dict(query.parameters)  # type: ignore[call-overload]
    unknown = sorted(set(params) - {"sets"})
    if unknown:
        raise ValueError(f"unknown parameter(s) {', '.join(unknown)} (only sets=K)")
    if "sets" not in params:
        return total
    raw = params["sets"]
    if not raw.isdigit() or int(raw) < 1:
        raise ValueError(f"sets={raw!r} must be a positive integer")
    return min(int(raw), total)


def _answer(query: zenoh.Query, state: _State, key: str, counters: dict[str, int]) -> None:
    counters["queries"] += 1
    try:
        if not state.ready.is_set():
            raise RuntimeError("the predictor is still fitting; ask again shortly")
        if state.payload is None or state.message is None:
            raise RuntimeError(f"the predictor failed: {state.error}")
        k = parse_request(query, len(state.message.sets))
    except (ValueError, RuntimeError) as exc:
        counters["errors"] += 1
        log.warning("get %s: %s", query.selector, exc)
        query.reply_err(str(exc))
        return
    payload = state.payload
    if k < len(state.message.sets):
        payload = encode(Endpoints(sets=state.message.sets[:k], report=state.message.report))
    query.reply(key, payload)


def _serve_queries(queryable: zenoh.Queryable, state: _State, key: str, counters: dict[str, int]) -> None:
    """Channel-style loop: answer each query as it arrives, until the queryable is undeclared."""
    for query in queryable:
        try:
            _answer(query, state, key, counters)
        except zenoh.ZError as exc:  # the querier went away before the reply: nothing to do
            log.warning("cannot reply to %s: %s", query.selector, exc)
        finally:
            query.drop()  # finalises the query now, so the querier is not left waiting for its timeout


def _metrics(state: _State, counters: dict[str, int], started: float) -> dict[str, Any]:
    values: dict[str, Any] = {
        "ready": state.payload is not None,
        "failed": state.error is not None,
        "uptime_s": time.time() - started,
        **counters,
    }
    if state.message is not None:
        rep = state.message.report
        values.update(
            sets=len(state.message.sets),
            train_s=float(rep.get("train_s") or 0.0),
            indicator=float(rep["indicator"]),
            accepted=bool(rep["accepted"]),
            rmse_fusion=float(rep["metrics"][f"fusion_{rep['weighting']}"]["rmse"]),
        )
    return values


def serve(args: Args, stop: threading.Event, room_cfg=None) -> int:
    """Run the service until ``stop`` is set; returns the exit status (1: cannot reach the bus, or
    the fit failed). ``room_cfg`` defaults to ``resolve_room(args)``."""
    cfg = args.predictor
    room_cfg = resolve_room(args) if room_cfg is None else room_cfg
    if not cfg.serve:  # fit (or load), write --out, done: no bus
        state = _State()
        _prepare(cfg, room_cfg, state)
        return 0 if state.error is None else 1
    keys = Keys(args.bus.run)
    session = open_session_or_log(args.bus, log, "predictor")
    if session is None:
        return 1
    started, state = time.time(), _State()
    counters = {"queries": 0, "errors": 0, "published": 0}
    with session, Role(ROLE, args.id, session, keys, args.status_file) as role:
        role.alive()
        queryable = role.queryable("endpoints", keys.endpoints())  # channel handler: served below
        publisher = role.publisher("endpoints", keys.endpoints())
        worker = threading.Thread(target=_prepare, args=(cfg, room_cfg, state), name="predictor-fit", daemon=True)
        worker.start()
        answering = threading.Thread(
            target=_serve_queries,
            args=(queryable, state, keys.endpoints(), counters),
            name="predictor-queries",
            daemon=True,
        )
        answering.start()
        metrics = Every(cfg.metrics_every_s, now=0.0)  # the first at once
        while not stop.is_set():
            if state.ready.is_set() and state.error is not None:
                break  # a bad model file or room: exit non-zero rather than serve nothing
            if state.ready.is_set() and state.payload is not None and counters["published"] == 0:
                publisher.put(state.payload)
                counters["published"] += 1
                sets = len(state.message.sets) if state.message is not None else 0  # set with the payload
                log.info("published %d endpoint sets on %s", sets, keys.endpoints())
                role.write_status(_metrics(state, counters, started), force=True)
            if metrics.due():
                values = _metrics(state, counters, started)
                role.publish_metrics(values)
                role.write_status(values)
            stop.wait(0.05)
        role.undeclare(queryable)  # ends the channel, and with it the answering loop
        answering.join(timeout=5.0)
        role.write_status(_metrics(state, counters, started), final=True)
    log.info("stopped after %d queries (%d errors)", counters["queries"], counters["errors"])
    return 0 if state.error is None else 1


def main(argv: list[str]) -> int:
    """`risnoma predictor [--config F] [flags]` runs the service; `risnoma predictor report [flags]`
    the report. Exit status: 0 clean stop, 1 bus unreachable or fit failed, 2 bad configuration."""
    if argv and argv[0] == "report":
        from risnoma.predictor.report import main as report_main

        return report_main(argv[1:])
    from risnoma.bus.role.process import STOP_DEADLINE_S, setup_process

    args = parse_role_args(Args, argv, prog="risnoma predictor", section=ROLE)  # bad file or values: exit 2
    stop = setup_process(ROLE, args.id, args.threads, stop_deadline_s=STOP_DEADLINE_S[ROLE])
    try:
        room_cfg = resolve_room(args)
    except (ValueError, TypeError) as exc:  # ConfigError and ConfigFileError are ValueErrors
        log.error("bad room configuration: %s", exc)
        return 2
    limit_threads(args.threads)
    return serve(args, stop, room_cfg)
