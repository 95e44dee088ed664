"""What made a run: risnoma's version, the libraries it stands on, and the git commit of the code
(read from package metadata and git, without importing torch)."""

from __future__ import annotations

import subprocess
from importlib import metadata
from pathlib import Path

LIBRARIES = ("torch", "torchrl", "tensordict", "eclipse-zenoh", "statsmodels", "numpy", "mcap")


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def versions() -> dict[str, str | None]:
    """{"risnoma": ..., "torch": ..., ..., "git_commit": ...} (None where unknown)."""
    out = {"risnoma": _version("risnoma"), **{lib: _version(lib) for lib in LIBRARIES}}
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=5
        )
        out["git_commit"] = commit.stdout.strip() if commit.returncode == 0 else None
    except (OSError, subprocess.TimeoutExpired):
        out["git_commit"] = None
    return out


def version_line() -> str:
    """`risnoma --version`'s line."""
    v = versions()
    libs = ", ".join(f"{lib} {v[lib]}" for lib in ("torch", "torchrl", "tensordict", "eclipse-zenoh") if v[lib])
    git_commit = v.get("git_commit")
    commit = f", commit {git_commit[:12]}" if git_commit else ""
    return f"risnoma {v['risnoma']} ({libs}{commit})"
