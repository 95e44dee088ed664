"""The table of simulation parameters: the paper's beside ours."""

from __future__ import annotations

from risnoma.experiments.report.common import _table


def _up_cell_embedding() -> int:
    """`[learner] cell_embedding` of deploy/local.toml, what `up` trains with."""
    from risnoma.bus.role.options import read_toml
    from risnoma.deploy.up_config import DEFAULT_CONFIG

    return int(read_toml(DEFAULT_CONFIG).get("learner", {}).get("cell_embedding", 0))


def _params_section() -> str:
    from risnoma.policy.config import LearnerConfig
    from risnoma.policy.room_config import RoomConfig
    from risnoma.replay.config import ReplayConfig

    room, lc, rc = RoomConfig(), LearnerConfig(), ReplayConfig()
    rows = [
        ["C, path loss at 1 m", "-30 dB", "-30 dB (room.md)", "same"],
        ["noise power", "-75 dBW", "-75 dBW (room.md)", "same"],
        ["path-loss exponents AP-robot / RIS-robot / AP-RIS", "3.5 / 2.8 / 2.2", "3.5 / 2.8 / 2.2", "same"],
        ["AP power, AP height, RIS height, room", "10 dBm, 2 m, 3 m, 8 x 6 m", "10 dBm, 2 m, 3 m, 8 x 6 m", "same"],
        ["K, K~ (elements per sub-surface)", "20, 5", f"{room.elements}, {room.sub_elements}", "same"],
        [
            "replay memory",
            "1000",
            f"{rc.capacity:,} (prioritized, alpha {rc.alpha}, beta {rc.beta_start} -> {rc.beta_end})",
            "larger, prioritized (Ape-X)",
        ],
        ["episodes", "10000", "about 1000 per single-process run (100k room steps); `up`: 3 minutes", "fewer"],
        ["minibatch", "64", f"{rc.batch_size} (`up` and `train`: [replay] batch_size)", "larger"],
        ["discount", "0.9", f"{lc.gamma}", "same" if abs(lc.gamma - 0.9) < 1e-9 else "differs"],
        ["learning rate", "0.05", f"{lc.lr} (Adam)", "smaller (the paper does not name its optimiser)"],
        [
            "epsilon",
            "0.1",
            "1 -> 0.05 over 40% of the frames (`train`); Ape-X 0.4^(1 + 7 min(i, 7)/7) for actor i "
            "(`up`: 0.4 and 0.16 for two actors)",
            "annealed / per actor",
        ],
        [
            "network",
            "not stated",
            f"MLP {list(lc.hidden)}, dueling heads per action branch ({lc.algo})"
            + (
                f"; `up`: each robot's cell also looks up a learned {width}-vector ([learner] cell_embedding)"
                if (width := _up_cell_embedding())
                else ""
            ),
            "ours",
        ],
        [
            "reward",
            "sum-rate with QoS",
            f"'{room.reward}' (room.md section 6): sum-rate, QoS shortfall penalised",
            "see room.md",
        ],
        [
            "termination",
            "all arrive",
            "all arrive, or the horizon (shortest path x (1 + slack)) runs out",
            "horizon added",
        ],
    ]
    return _table(["parameter", "paper", "ours", "departure"], rows)
