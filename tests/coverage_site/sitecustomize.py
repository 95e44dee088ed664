"""Test-only: coverage's tracer pauses while a module outside the measured package is first imported.

`make test` measures every process the tests start (pyproject.toml's [tool.coverage.run] patch), and
coverage.py's C tracer on Python 3.11 sees every line any Python code runs, measured or not: a role
importing torch, torchrl and tensordict under it spent 6.4-7.6 CPU-s against 4.7-5.0 without. No
risnoma line runs while another package's module executes its body, so pausing the tracer then
loses nothing measured (but for a risnoma module first imported by such a body, say a helper of
tests/: its module-level lines go unmeasured in that process, and the test process measures them
when it imports the module itself); tests/conftest.py puts this folder on the PYTHONPATH of the processes the
tests start (Python imports `sitecustomize` at start-up, after coverage's own .pth has started it).

The tracer is paused and resumed (coverage's Collector.pause/resume, not Coverage.stop/start, which
would drop the frames already running: the rest of a function that imports lazily would go
unmeasured). Only in the main thread and while coverage has one tracer: with threads the tracers
are per thread, and a resume would hand the main thread another thread's. Where coverage's internals
are not as expected the import runs traced: slower, never wrong.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import sys
import threading
from types import ModuleType
from typing import Any


def _collector(name: str) -> Any:
    """Coverage's collector when the import of `name` may run paused, else None: coverage is running
    in this process, `name` is outside the packages it measures (its config's source_pkgs), and this
    is the main thread with the only tracer."""
    if threading.current_thread() is not threading.main_thread() or "coverage" not in sys.modules:
        return None
    cov = sys.modules["coverage"].Coverage.current()
    measured = {pkg.partition(".")[0] for pkg in getattr(getattr(cov, "config", None), "source_pkgs", None) or ()}
    if not measured or name.partition(".")[0] in measured:
        return None
    collector = getattr(cov, "_collector", None)
    tracers = getattr(collector, "tracers", None)
    if not isinstance(tracers, list) or len(tracers) != 1 or not hasattr(collector, "pause"):
        return None
    return collector


class _UntracedLoader(importlib.abc.Loader):
    """Runs another loader's module body with coverage paused."""

    depth = 0  # a module imported while another is paused is already untraced

    def __init__(self, loader: importlib.abc.Loader) -> None:
        self.loader = loader

    def __getattr__(self, name: str) -> Any:  # get_resource_reader, is_package, ...: the real loader's
        return getattr(self.loader, name)

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        return self.loader.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        collector = None if _UntracedLoader.depth else _collector(module.__name__)
        _UntracedLoader.depth += 1
        if collector is not None:
            collector.pause()
        try:
            self.loader.exec_module(module)
        finally:
            _UntracedLoader.depth -= 1
            if collector is not None:
                collector.resume()


class UntracedImports(importlib.abc.MetaPathFinder):
    """First on sys.meta_path: finds a module as the other finders would, and wraps its loader."""

    def find_spec(
        self, name: str, path: Any, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        if _collector(name) is None:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(name, path, target)
            if spec is not None:
                break
        else:
            return None
        if spec.loader is not None and hasattr(spec.loader, "exec_module"):
            spec.loader = _UntracedLoader(spec.loader)
        return spec


def install() -> None:
    if not any(isinstance(finder, UntracedImports) for finder in sys.meta_path):
        sys.meta_path.insert(0, UntracedImports())


install()
