"""`risnoma run` (what `make run` runs): the main job on the embedded default configuration.

Until the distributed system lands this is the simulator demo: random and shortest-path
episodes on the default room, with a readable summary.
"""
from __future__ import annotations

import argparse

import torch


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="risnoma run", description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4, help="endpoint sets to roll out")
    args = parser.parse_args(argv)
    torch.set_num_threads(2)
    from actors.room import RoomConfig
    from actors.room.demo import demo

    demo(RoomConfig(), episodes=args.episodes)
    return 0
