"""The predictor service over Zenoh on localhost: a router-mode session on a free port, scouting off.

The service runs as a real process (`risnoma predictor ...`, forked as `up` forks it: tests/forked.py) with a tiny model;
it must publish its Endpoints, answer a `get`, answer malformed requests with an error reply and
keep running, declare its liveliness token and publish metrics. Like every role it reads the
system configuration file (`--config`: [bus], [predictor], [room]) with flags overriding it, and
exits 2 on a bad configuration, 1 when the bus is unreachable.
"""

from __future__ import annotations

import signal
import textwrap
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import forked
import numpy as np
import pytest
import zenoh
from forked import Role

from risnoma.bus.net.keys import Keys
from risnoma.bus.net.session import BusConfig, open_session
from risnoma.bus.testing import free_port, stop_process
from risnoma.bus.wire.codec import decode
from risnoma.bus.wire.messages import Endpoints, Metrics
from risnoma.predictor.endpoints import endpoints_to_tensordict
from risnoma.predictor.snap import check

pytestmark = pytest.mark.xdist_group("processes")  # starts processes: all such tests share one worker

RUN = "predtest"
KEYS = Keys(RUN)
N = 20
FAST_FLAGS = [
    "--n",
    str(N),
    "--seed",
    "1",
    "--retries",
    "0",
    "--p",
    "1",
    "--d",
    "0",
    "--q",
    "0",
    "--epochs",
    "15",
    "--metrics-every-s",
    "0.3",
]


@pytest.fixture()
def router() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(BusConfig(mode="router", listen=[endpoint], connect=[]))
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture()
def client(router: str) -> Iterator[zenoh.Session]:
    session = open_session(BusConfig(mode="client", connect=[router], run=RUN))
    try:
        yield session
    finally:
        session.close()


@pytest.fixture()
def start_service(router: str, tmp_path: Path) -> Iterator[Callable[..., Role]]:
    procs: list[Role] = []

    def start(*argv: str) -> Role:
        """The service with `argv` (default: the router, the run and FAST_FLAGS), forked (tests/forked.py)."""
        argv = argv or ("--connect", router, "--run", RUN, *FAST_FLAGS)
        procs.append(Role(["predictor", *argv], tmp_path / "predictor.log"))
        return procs[-1]

    yield start
    for proc in procs:
        stop_process(proc)


def _get(session: zenoh.Session, selector: str, payload: bytes | None = None) -> list[zenoh.Reply]:
    return list(session.get(selector, payload=payload, timeout=5.0))


def _get_ok(session: zenoh.Session, proc: Role, deadline_s: float = 90.0) -> Endpoints:
    """Ask until the service is ready (it replies with an error while it is still fitting)."""
    deadline = time.monotonic() + deadline_s
    last = "no reply"
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"service exited early with status {proc.returncode}"
        for reply in _get(session, KEYS.endpoints()):
            if reply.ok is not None:
                return decode(reply.ok.payload.to_bytes(), expected=Endpoints, source=KEYS.endpoints())
            last = reply.err.payload.to_string()
        time.sleep(0.3)
    pytest.fail(f"no Endpoints within {deadline_s} s (last: {last})")


def test_service_answers_get_and_survives_malformed_requests(
    client: zenoh.Session, start_service: Callable[..., Role]
) -> None:
    published: list[bytes] = []
    metrics: list[bytes] = []
    # Callbacks stay trivial: append the bytes, decode later.
    sub_e = client.declare_subscriber(KEYS.endpoints(), lambda s: published.append(s.payload.to_bytes()))
    sub_m = client.declare_subscriber(KEYS.metrics("predictor", "0"), lambda s: metrics.append(s.payload.to_bytes()))
    service = start_service()  # after the subscribers, so they see the one publication

    msg = _get_ok(client, service)
    sets = np.array(msg.sets)
    assert sets.shape == (N, 3, 4)
    assert msg.report["n"] == N and "metrics" in msg.report and msg.report["generator"] == "drift"
    td = endpoints_to_tensordict(msg)
    from risnoma.actors.room import Geometry
    from risnoma.policy.room_config import RoomConfig

    cfg = RoomConfig()
    cells = np.concatenate([td["start_cell"].numpy(), td["goal_cell"].numpy()], axis=-1)
    assert check(cells, Geometry(cfg).free, cfg.cell, cfg.start_band, cfg.goal_band) == []

    # Malformed requests: a payload, an unknown parameter, a bad count. Each gets an error reply.
    for selector, payload, words in (
        (KEYS.endpoints(), b"\x00garbage", "no payload"),
        (KEYS.endpoints() + "?colour=red", None, "unknown parameter"),
        (KEYS.endpoints() + "?sets=abc", None, "positive integer"),
    ):
        replies = _get(client, selector, payload)
        assert len(replies) == 1 and replies[0].err is not None, selector
        assert words in replies[0].err.payload.to_string()
        assert service.poll() is None

    # Still up and still answering, with a valid parameter too.
    replies = _get(client, KEYS.endpoints() + "?sets=2")
    assert replies and replies[0].ok is not None
    two = decode(replies[0].ok.payload.to_bytes(), expected=Endpoints)
    assert two.sets == msg.sets[:2]

    alive = [str(r.ok.key_expr) for r in client.liveliness().get(KEYS.alive_all(), timeout=2.0) if r.ok]
    assert KEYS.alive("predictor", "0") in alive

    # The three malformed requests were counted before their replies: a later metrics message has them.
    def counted(m: bytes) -> bool:
        values = decode(m, expected=Metrics).values
        return bool(values.get("ready")) and values.get("errors", 0) >= 3

    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and not (metrics and counted(metrics[-1])):
        time.sleep(0.1)
    last = decode(metrics[-1], expected=Metrics)
    assert last.role == "predictor" and last.values["ready"] is True and last.values["errors"] >= 3
    assert published and decode(published[0], expected=Endpoints).sets == msg.sets
    sub_e.undeclare()
    sub_m.undeclare()

    service.send_signal(signal.SIGTERM)
    assert service.wait(timeout=15) == 0


def _write_config(path: Path, text: str) -> Path:
    path.write_text(textwrap.dedent(text))
    return path


def test_service_reads_the_system_config_and_flags_override_it(
    router: str, client: zenoh.Session, start_service: Callable[..., Role], tmp_path: Path
) -> None:
    """[bus] (endpoints, run), [predictor] (n, seed, ...), [predictor.lstm] and [predictor.arima]
    come from --config; --hidden on the command line beats the file's; --id names the process."""
    n = 16
    config = _write_config(
        tmp_path / "system.toml",
        f"""
        [bus]
        mode = "client"
        connect = ["{router}"]
        run = "{RUN}"

        [room]
        elements = 20

        [predictor]
        n = {n}
        seed = 1
        retries = 0
        metrics_every_s = 0.3

        [predictor.lstm]
        epochs = 15
        window = 10
        hidden = 64

        [predictor.arima]
        p = [1]
        d = [0]
        q = [0]
        """,
    )
    service = start_service("--config", str(config), "--hidden", "8", "--id", "7")
    msg = _get_ok(client, service)
    assert np.array(msg.sets).shape == (n, 3, 4)
    assert msg.report["n"] == n
    assert msg.report["lstm"] == {"window": 10, "hidden": 8, "layers": 1}  # file's window, flag's hidden
    alive = [str(r.ok.key_expr) for r in client.liveliness().get(KEYS.alive_all(), timeout=2.0) if r.ok]
    assert KEYS.alive("predictor", "7") in alive
    service.send_signal(signal.SIGTERM)
    assert service.wait(timeout=15) == 0


def test_config_file_fills_bus_security_and_predictor_tables(tmp_path: Path) -> None:
    from risnoma.bus.role.options import parse_role_args
    from risnoma.predictor.model import ModelConfig
    from risnoma.predictor.service import Args, resolve_room

    config = _write_config(
        tmp_path / "system.toml",
        """
        [bus]
        connect = ["tls/10.0.0.5:7447"]
        connect_timeout_s = 3.0
        [bus.security]
        root_ca = "ca.pem"
        user = "alice"
        password_file = "pw.txt"
        [room]
        elements = 40
        [predictor]
        n = 30
        generator = "uniform"
        threshold = 0.5
        [predictor.arima]
        p = [1, 2]
        """,
    )
    args = parse_role_args(Args, ["--config", str(config), "--n", "40", "--id", "2"], "risnoma predictor", "predictor")
    assert args.id == "2" and args.bus.connect == ["tls/10.0.0.5:7447"] and args.bus.connect_timeout_s == 3.0
    assert (args.bus.security.root_ca, args.bus.security.user, args.bus.security.password_file) == (
        "ca.pem",
        "alice",
        "pw.txt",
    )
    assert args.predictor.n == 40 and args.predictor.generator == "uniform"  # the flag beats the file
    model = args.predictor.model_config()
    assert type(model) is ModelConfig and model.threshold == 0.5 and model.arima.p == (1, 2)
    assert resolve_room(args).elements == 40  # the [room] table of --config
    other = _write_config(tmp_path / "room.toml", "[room]\nelements = 10\n")
    args = parse_role_args(Args, ["--config", str(config), "--room", str(other)], "p", "predictor")
    assert resolve_room(args).elements == 10  # --room overrides the [room] table


@pytest.mark.parametrize(
    ("table", "words"),
    [
        ("[predictor]\nbogus = 1\n", "[predictor]: unknown field(s) bogus"),
        ("[predictor.lstm]\nepoch = 5\n", "[predictor.lstm]: unknown field(s) epoch"),
        ("[predictor]\nn = 5\n", "n must be >= 10"),
    ],
)
def test_bad_predictor_table_exits_2_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], table: str, words: str
) -> None:
    from risnoma.predictor.service import main

    config = _write_config(tmp_path / "bad.toml", table)
    with pytest.raises(SystemExit) as exc:
        main(["--config", str(config)])
    assert exc.value.code == 2
    assert words in capsys.readouterr().err


def test_cli_exit_codes_bad_key_bad_room_and_unreachable_bus(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Through `risnoma predictor`: 2 on a bad [predictor] key (refused while parsing, so shown in this
    process) or [room] table (the message names it), 1 when no router answers."""
    from risnoma.deploy.cli import main

    def run(config: Path) -> Role:
        return forked.run(["predictor", "--config", str(config)], config.with_suffix(".log"), timeout=120)

    with pytest.raises(SystemExit) as bad_key:
        main(["predictor", "--config", str(_write_config(tmp_path / "key.toml", "[predictor]\nnn = 30\n"))])
    assert bad_key.value.code == 2 and "unknown field(s) nn" in capsys.readouterr().err
    bad_room = run(_write_config(tmp_path / "room.toml", "[room]\nbogus = 5\n"))
    assert bad_room.returncode == 2 and "bogus" in bad_room.output()
    nobody = run(
        _write_config(
            tmp_path / "bus.toml",
            f"""
        [bus]
        connect = ["tcp/127.0.0.1:{free_port()}"]
        connect_timeout_s = 1.0
        """,
        )
    )
    assert nobody.returncode == 1 and "could not reach" in nobody.output()


def test_report_subcommand_still_dispatches(capsys: pytest.CaptureFixture[str]) -> None:
    from risnoma.predictor.service import main

    assert main(["report", "--n", "5"]) == 2  # rejected by the report's own check, before any fit
    assert "risnoma predictor report" in capsys.readouterr().err


def test_report_table_shows_rmse_and_indicator_of_every_model() -> None:
    from rich.console import Console

    from risnoma.predictor.model import MODELS
    from risnoma.predictor.report import SHORT, render

    rows = []
    for k, (g, n) in enumerate((("drift", 50), ("uniform", 100))):
        row = {"generator": g, "n": n, "seeds": 3, "accepted": 2 - k, "train_s": 1.5}
        for j, m in enumerate(MODELS):
            row[m] = {
                "rmse": 0.1 + 0.01 * j + 0.1 * k,
                "rmse_std": 0.0,
                "rmse_m": 0.0,
                "indicator": 0.3 + 0.01 * j + 0.1 * k,
            }
        rows.append(row)
    console = Console(width=100, record=True, force_terminal=False)
    render(rows, console)
    text = console.export_text()
    assert max(len(line) for line in text.splitlines()) <= 100
    for m in MODELS:
        assert SHORT[m] in text
    for row in rows:
        for m in MODELS:
            assert f"{row[m]['rmse']:.4f}" in text and f"I {row[m]['indicator']:.3f}" in text
