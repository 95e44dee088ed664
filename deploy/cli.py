"""The `risnoma` command: one entry point, one sub-command per role or tool.

Each sub-command lives with the code it runs and is imported only when used, so
`risnoma --help` is instant and a role's dependencies load only in that role's process.
Every target is a function `main(argv: list[str]) -> int` that parses its own flags.
"""

from __future__ import annotations

import importlib
import sys

# name -> (module:function, one-line help). The order is the order of `risnoma --help`.
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("risnoma.deploy.run:main", "the main job on the default configuration (what `make run` runs)"),
    "room": ("risnoma.actors.room.cli:main", "the simulator: `room rates`, `room map`, `room demo`"),
    "train": ("risnoma.learner.train:main", "train D3QN in one process (the reference for `risnoma up`)"),
    "evaluate": ("risnoma.learner.evaluate:main", "roll out a learned or baseline policy on fixed endpoints"),
    "up": ("risnoma.deploy.up:main", "start router, replay, learner, predictor, actors and recorder on this machine"),
    "status": ("risnoma.deploy.fleet:main", "every live process of a run on any host, from the bus"),
    "reproduce": (
        "risnoma.experiments.reproduce:main",
        "every results figure of the paper from trained agents, REPORT.md",
    ),
    "router": ("risnoma.bus.cli:router_main", "a Zenoh router-mode session every other process connects to"),
    "actor": ("risnoma.actors.actor:main", "the actor role: steps rooms, publishes transitions"),
    "actors": (
        "risnoma.deploy.actor_host:main",
        "the actors of one host (--count N), forked from one fork server, watched",
    ),
    "replay": ("risnoma.replay.service:main", "the prioritized replay service"),
    "learner": ("risnoma.learner.service:main", "the learner role: trains on replay batches, publishes weights"),
    "predictor": ("risnoma.predictor.service:main", "the LSTM-ARIMA endpoint predictor service (`predictor report`)"),
    "record": ("risnoma.bus.cli:record_main", "capture every message of a run to an MCAP file"),
    "inspect": ("risnoma.bus.cli:inspect_main", "summarise, decode or export an MCAP capture"),
    "play": ("risnoma.bus.cli:play_main", "publish an MCAP capture back onto Zenoh"),
    "secure": (
        "risnoma.bus.cli:secure_main",
        "`secure init DIR`: a CA, a certificate per role, the router's access rules",
    ),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = [
        "usage: risnoma <command> [options]   (risnoma <command> --help for its options; risnoma --version)",
        "",
        "commands:",
    ]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Dispatch `risnoma <command> ...` to the command's own `main(argv)`."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] in ("-V", "--version", "version"):
        from risnoma.deploy.versions import version_line

        print(version_line())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"risnoma: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    target = COMMANDS[name][0]
    module_name, func_name = target.split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and module_name.startswith(exc.name):
            print(f"risnoma: command {name!r} is not available yet ({module_name} is missing)", file=sys.stderr)
            return 2
        raise
    return int(getattr(module, func_name)(rest) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
