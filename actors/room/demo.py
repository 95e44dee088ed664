"""`risnoma room demo`: baseline episodes on fixed endpoint sets, with a readable summary."""

from __future__ import annotations

import time
from collections.abc import Sequence

from rich.console import Console
from rich.table import Table

from risnoma.actors.room.episodes import EpisodeReport, endpoint_sets, mean_report, run_episodes
from risnoma.actors.room.policies import POLICIES
from risnoma.policy.room_config import RoomConfig


def compare_table(title: str, results: dict[str, list[EpisodeReport]]) -> Table:
    """One row per policy: the means of room.md section 8 over the same endpoint sets."""
    table = Table(
        title=title, caption="sum-rate: trajectory sum of sum_i R_i (bit/s/Hz); QoS viol.: robot-steps below R_bar"
    )
    for col in ("policy", "sum-rate", "return", "steps", "path m/robot", "QoS viol.", "refused", "arrived"):
        table.add_column(col, justify="right")
    for name, reports in results.items():
        m = mean_report(reports)
        table.add_row(
            name,
            f"{m['sum_rate']:.2f}",
            f"{m['episode_return']:.2f}",
            f"{m['steps']:.1f}",
            ", ".join(f"{v:.2f}" for v in m["path_length"]),
            f"{m['qos_violations']:.1f}",
            f"{m['refused']:.1f}",
            f"{m['arrived']:.0%}",
        )
    return table


def demo(
    config: RoomConfig, episodes: int = 4, seed: int = 0, policies: Sequence[str] = ("random", "shortest")
) -> dict[str, list[EpisodeReport]]:
    console = Console()
    sets = endpoint_sets(config, episodes, seed)
    console.print(
        f"[bold]{config.scheme}[/bold] room, K = {config.elements}, {config.robots} robots; "
        f"{episodes} endpoint sets (seed {seed})"
    )
    results: dict[str, list[EpisodeReport]] = {}
    for name in policies:
        start = time.perf_counter()
        with console.status(f"{name}: rolling out {episodes} episodes") as status:

            def progress(t: int, horizon: int, running: int, name: str = name, start: float = start) -> None:
                spent = time.perf_counter() - start
                left = spent / max(t, 1) * max(horizon - t, 0)
                status.update(
                    f"{name}: step {t} of at most {horizon}, {running} of {episodes} episodes running, "
                    f"{spent:.0f} s so far, at most ~{left:.0f} s left"
                )

            results[name] = run_episodes(config, POLICIES[name](config), sets, seed, on_step=progress)
        console.print(f"  {name}: done in {time.perf_counter() - start:.1f} s")
    console.print(compare_table("Baseline policies on the same endpoint sets", results))
    return results
