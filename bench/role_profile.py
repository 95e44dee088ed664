"""Where the time goes in each role: py-spy profiles of `risnoma up` and of `risnoma train`, one after the other.

    python bench/role_profile.py [--seconds 20] [--start-s 10] [--actors 2] [--rate 20] [--out DIR]

Runs `risnoma up --actors N --no-predictor` (`up` itself, its fork server, router, replay, learner,
N actors on `deploy/local.toml`) and then the single-process trainer `risnoma train` on the same
file; from --start-s after each launch it records every process for --seconds with py-spy
(sampling at --rate Hz without pausing the process) and reads CPU times from /proc. Prints the
machine's busy and idle cores and py-spy's own CPU in the window, then per process:
- CPU: the share of one core it used (/proc: every thread, native ones included, such as Zenoh's);
- python: the share of samples in which one of its Python threads was not idle (running, or
  runnable and waiting for a core: py-spy cannot tell those apart);
- "ours": each sample charged to the deepest frame in risnoma's own code (so a torch call is
  charged to the risnoma function that made it), the top entries with their share of the window;
- "leaf": each sample charged to the package of its innermost Python frame (torch, tensordict,
  zenoh, python for the standard library, ...). py-spy sees Python frames only: a torch kernel
  called straight from a risnoma line counts as risnoma there, and a Rust thread (Zenoh's) not at
  all, which is what the CPU column adds.
The learner's updates/s are `up`'s budget window (its summary.json) and the single process's last
metrics row. Profiles are kept in --out (py-spy's raw collapsed stacks, one file per process: load them
into speedscope or flamegraph.pl to look closer). Needs py-spy (`pip install -e '.[profile]'`) and
permission to trace the processes (root, or ptrace_scope 0).
"""

from __future__ import annotations

import argparse
import collections
import csv
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy" / "local.toml"
OURS = ("actors", "bus", "deploy", "experiments", "learner", "policy", "predictor", "replay")
CLOCK = os.sysconf("SC_CLK_TCK")


def parse_raw(text: str) -> list[tuple[str, list[str], int]]:
    """py-spy's raw output with --threads: one `thread (TID): NAME;frame;frame COUNT` per line ->
    (thread, frames root first, count). A frame reads `function (file:line)`."""
    stacks = []
    for line in text.splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        thread, *frames = stack.split(";")
        stacks.append((thread, frames, int(count)))
    return stacks


def _file(frame: str) -> str:
    """`f (learner/loss.py:170)` -> `learner/loss.py`; a frame without a file -> ''."""
    if not frame.endswith(")") or " (" not in frame:
        return ""
    return frame.rsplit(" (", 1)[1][:-1].rsplit(":", 1)[0].removeprefix("risnoma/")


def _is_ours(frame: str) -> bool:
    path = _file(frame)
    return "/" in path and path.split("/", 1)[0] in OURS and "site-packages" not in path


def own_site(frames: list[str]) -> str:
    """The deepest frame in risnoma's own code, as `file function` (the role's entry frames when the
    sample is inside no risnoma function at all)."""
    for frame in reversed(frames):
        if _is_ours(frame):
            return f"{_file(frame)} {frame.rsplit(' (', 1)[0]}"
    return "(outside risnoma)"


def leaf_package(frames: list[str]) -> str:
    """The package of the innermost frame: torch, tensordict, torchrl, zenoh, numpy, risnoma, or
    python (the standard library, e.g. a queue's wait)."""
    if not frames:
        return "(no frame)"
    if _is_ours(frames[-1]):
        return "risnoma"
    path = _file(frames[-1])
    top = path.split("/", 1)[0] if "/" in path else path
    return top if top in ("torch", "tensordict", "torchrl", "zenoh", "numpy", "mcap", "statsmodels") else "python"


def summarise(stacks: list[tuple[str, list[str], int]], seconds: float, rate: float, top: int = 8) -> dict:
    """Shares of the window (1.0 = one thread running the whole time) per own site and per leaf package."""
    window = seconds * rate
    sites: collections.Counter[str] = collections.Counter()
    leaves: collections.Counter[str] = collections.Counter()
    threads: collections.Counter[str] = collections.Counter()
    for thread, frames, count in stacks:
        if not frames:
            continue  # py-spy saw the thread but no Python frame
        sites[own_site(frames)] += count
        leaves[leaf_package(frames)] += count
        threads[thread.split(": ", 1)[-1]] += count
    return {
        "python": sum(threads.values()) / window,
        "threads": {k: v / window for k, v in threads.most_common()},
        "ours": [(k, v / window) for k, v in sites.most_common(top)],
        "leaf": [(k, v / window) for k, v in leaves.most_common()],
    }


def _cpu_s(pid: int) -> float:
    """user + system CPU seconds of a process (every thread), from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK


def _machine() -> tuple[float, float]:
    """(busy, idle) CPU seconds of the whole machine so far, from /proc/stat (idle includes iowait)."""
    ticks = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = ticks[3] + ticks[4]
    return (sum(ticks[:8]) - idle) / CLOCK, idle / CLOCK


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(entry.name))
            except (OSError, IndexError, ValueError):
                continue  # gone meanwhile
    return out


def _name(pid: int) -> str | None:
    """`learner-0`, `actor-1`, `router`, `up`, `train`, `fork-server` from a process's command line;
    None for anything else."""
    try:
        argv = [a for a in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0") if a]
    except OSError:
        return None
    if len(argv) == 1:  # setproctitle writes one string
        argv = argv[0].split()
    if argv[:2] == ["risnoma", "fork-server"]:
        return "fork-server"
    if "risnoma.deploy.cli" not in argv:
        return None
    command = argv[argv.index("risnoma.deploy.cli") + 1]
    ident = argv[argv.index("--id") + 1] if "--id" in argv else None
    return f"{command}-{ident}" if ident is not None else command


def processes(root: int) -> dict[str, int]:
    """Every risnoma role under `root` (the process itself included), by name."""
    found, todo = {}, [root]
    while todo:
        pid = todo.pop()
        name = _name(pid)
        if name is not None:
            found[name] = pid
        todo.extend(_children(pid))
    return found


def profile(launch: list[str], expect: set[str], args: argparse.Namespace, folder: Path) -> tuple[dict, int]:
    """Launch, wait --start-s, record every expected process for --seconds, stop with SIGINT.
    Returns per process {cpu, profile summary} and the exit status."""
    folder.mkdir(parents=True, exist_ok=True)
    log = open(folder / "run.log", "w")
    launched = time.monotonic()
    proc = subprocess.Popen(launch, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        found: dict[str, int] = {}
        while time.monotonic() - launched < args.start_s or not expect <= set(found):
            if proc.poll() is not None:
                raise SystemExit(f"{launch[3]} exited {proc.returncode} before the window; see {folder / 'run.log'}")
            if time.monotonic() - launched > args.start_s + 60:
                raise SystemExit(f"{launch[3]}: found {sorted(found)} of {sorted(expect)} after a minute")
            found = processes(proc.pid)
            time.sleep(0.2)
        cpu0 = {name: _cpu_s(pid) for name, pid in found.items()}
        machine0 = _machine()
        spent0 = resource.getrusage(resource.RUSAGE_CHILDREN)  # only py-spy's children end in the window
        spies = {
            name: subprocess.Popen(
                [
                    args.py_spy,
                    "record",
                    "--pid",
                    str(pid),
                    "--duration",
                    str(args.seconds),
                    "--rate",
                    str(args.rate),
                    "--format",
                    "raw",
                    "--threads",
                    "--nonblocking",
                    "--output",
                    str(folder / f"{name}.txt"),
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
            for name, pid in found.items()
        }
        begun = time.monotonic()
        errors = {name: spy.communicate(timeout=args.seconds + 60)[1] for name, spy in spies.items()}
        window = time.monotonic() - begun
        cpu = {name: (_cpu_s(pid) - cpu0[name]) / window for name, pid in found.items()}
        spent1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        machine1 = _machine()
        cpu["(machine busy)"] = (machine1[0] - machine0[0]) / window
        cpu["(machine idle)"] = (machine1[1] - machine0[1]) / window
        cpu["(py-spy)"] = (spent1.ru_utime + spent1.ru_stime - spent0.ru_utime - spent0.ru_stime) / window
    finally:
        proc.send_signal(signal.SIGINT)  # a clean stop, as a person would
        try:
            rc = proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            rc = proc.wait()
        log.close()
    result = {
        k: {"cpu": cpu[k], "python": 0.0, "threads": {}, "ours": [], "leaf": []}
        for k in ("(machine busy)", "(machine idle)", "(py-spy)")
    }
    for name in sorted(found):
        raw = folder / f"{name}.txt"
        if not raw.exists():
            raise SystemExit(f"py-spy wrote nothing for {name}: {errors[name].strip()[-500:]}")
        result[name] = {"cpu": cpu[name], **summarise(parse_raw(raw.read_text()), args.seconds, args.rate)}
    return result, rc


def _updates_per_s_up(folder: Path) -> float | None:
    """The learner's updates over the run's budget window, from its summary."""
    try:
        b = json.loads((folder / "summary.json").read_text())["budget"]
    except (OSError, KeyError, ValueError):
        return None
    return (b["at_end"]["updates"] - b["at_start"]["updates"]) / max(b["seconds"], 1e-9)


def _updates_per_s_single(folder: Path) -> float | None:
    try:
        rows = list(csv.DictReader(open(folder / "metrics.csv")))
    except OSError:
        return None
    return float(rows[-1]["updates_per_s"]) if rows else None


def report(title: str, result: dict, updates_per_s: float | None) -> None:
    print(f"\n== {title}" + (f"; learner {updates_per_s:.1f} updates/s" if updates_per_s else ""))
    print(f"{'process':>14} {'CPU':>6} {'python':>7}   where its Python threads were (share of the window)")
    for name, r in result.items():
        if name.startswith("("):  # the machine's busy and idle time, py-spy's own CPU
            print(f"{name:>14} {r['cpu']:>6.0%}")
            continue
        leaf = ", ".join(f"{k} {v:.0%}" for k, v in r["leaf"] if v >= 0.01)
        print(f"{name:>14} {r['cpu']:>6.0%} {r['python']:>7.0%}   leaf: {leaf}")
        for site, share in r["ours"]:
            if share >= 0.01:
                print(f"{'':>31}{share:>5.0%}  {site}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--seconds", type=int, default=20, help="profiled window of each run (whole seconds: py-spy's --duration)"
    )
    p.add_argument("--start-s", type=float, default=10.0, help="the window opens this long after the launch")
    p.add_argument("--actors", type=int, default=2)
    p.add_argument(
        "--rate", type=int, default=20, help="py-spy samples per second (20: py-spy itself ~0.1 core for 7 processes)"
    )
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "role_profile")
    p.add_argument("--no-single", action="store_true", help="profile `up` only")
    args = p.parse_args()
    if args.seconds <= 0 or args.rate <= 0 or args.actors < 1:
        p.error("--seconds and --rate must be > 0, --actors >= 1")
    args.py_spy = shutil.which("py-spy", path=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    if args.py_spy is None:
        raise SystemExit("py-spy not found: pip install -e '.[profile]' (or pip install py-spy)")
    from risnoma.deploy.up_config import up_command

    stamp = time.strftime("%Y%m%d-%H%M%S")
    up_folder = args.out / f"up-{stamp}"
    minutes = (args.start_s + args.seconds + 30) / 60  # SIGINT ends it sooner
    up_cmd = up_command(
        DEPLOY,
        f"profile-{stamp}-{os.getpid()}",
        up_folder,
        "--actors",
        str(args.actors),
        "--minutes",
        f"{minutes:.2f}",
        "--no-predictor",
        "--no-view",
    )
    expect = {"up", "fork-server", "router", "replay-0", "learner-0", *(f"actor-{i}" for i in range(args.actors))}
    print(
        f"py-spy at {args.rate} Hz, window {args.seconds:g} s from {args.start_s:g} s after each launch; "
        f"profiles in {args.out}",
        flush=True,
    )
    up, up_rc = profile(up_cmd, expect, args, up_folder)
    report(f"risnoma up --actors {args.actors} --no-predictor (exit {up_rc})", up, _updates_per_s_up(up_folder))
    if not args.no_single:
        single_folder = args.out / f"single-{stamp}"
        single_cmd = [
            sys.executable,
            "-m",
            "risnoma.deploy.cli",
            "train",
            "--config",
            str(DEPLOY),
            "--frames",
            "140000",
            "--out",
            str(single_folder),
            "--eval-episodes",
            "0",
            "--no-progress",
        ]
        single, single_rc = profile(single_cmd, {"train"}, args, single_folder)
        report(f"risnoma train (the single process, exit {single_rc})", single, _updates_per_s_single(single_folder))
    total = sum(r["cpu"] for name, r in up.items() if not name.startswith("("))
    print(
        f"\nup: CPU of all its processes {total:.2f} cores of {os.cpu_count()}; "
        f"learner {up['learner-0']['cpu']:.0%} of a core, its Python {up['learner-0']['python']:.0%} busy"
    )
    return 0 if up_rc == 0 and (args.no_single or single_rc == 0) else 1


if __name__ == "__main__":
    raise SystemExit(main())
