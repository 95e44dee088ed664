"""The tests' coverage hook (tests/coverage_site/sitecustomize.py): a module outside the measured
package imports with coverage paused, and no measured line is lost for it, the rest of a function
that imports lazily included."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import coverage
import pytest

pytestmark = pytest.mark.xdist_group("processes")  # starts processes: all such tests share one worker
SITE = Path(__file__).with_name("coverage_site")


def test_other_packages_import_untraced_and_every_measured_line_is_measured(tmp_path: Path) -> None:
    (tmp_path / "measured").mkdir()
    (tmp_path / "measured" / "__init__.py").write_text("")
    lazy = tmp_path / "measured" / "lazy.py"
    lazy.write_text(
        textwrap.dedent(
            """\
            import sys
            import outside_a
            AFTER_TOP = sys.gettrace() is not None
            def work():
                import outside_b
                traced = sys.gettrace() is not None
                return outside_b.TRACED, traced
            B_TRACED, AFTER_LAZY = work()
            """
        )
    )
    for name in ("outside_a", "outside_b"):
        (tmp_path / f"{name}.py").write_text("import sys\nTRACED = sys.gettrace() is not None\n")
    rc = tmp_path / ".coveragerc"
    rc.write_text(f"[run]\nsource_pkgs = measured\ndata_file = {tmp_path / '.coverage'}\n")
    probe = (
        "import json, outside_a, measured.lazy as m; "
        "print(json.dumps([outside_a.TRACED, m.B_TRACED, m.AFTER_TOP, m.AFTER_LAZY, "
        "type(outside_a.__spec__.loader).__name__]))"
    )
    env = {**os.environ, "COVERAGE_PROCESS_START": str(rc), "PYTHONPATH": os.pathsep.join([str(SITE), str(tmp_path)])}
    env.pop("COVERAGE_PROCESS_CONFIG", None)  # this suite's own measurement, if any, stays out of it
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    a_traced, b_traced, after_top, after_lazy, loader = json.loads(done.stdout.strip().splitlines()[-1])
    assert (a_traced, b_traced) == (False, False)  # the other modules ran paused ...
    assert (after_top, after_lazy) == (True, True)  # ... and the measured frames traced again after them
    assert loader == "_UntracedLoader"
    cov = coverage.Coverage(config_file=str(rc))
    cov.combine(strict=True) if list(tmp_path.glob(".coverage.*")) else None
    cov.load()
    _, statements, _, missing, _ = cov.analysis2(str(lazy))
    assert statements and not missing, missing  # the lines after each import, in the module and the function


def test_the_measured_package_imports_traced(tmp_path: Path) -> None:
    """Nothing of what is measured is paused: a measured module's own body runs traced."""
    (tmp_path / "measured").mkdir()
    (tmp_path / "measured" / "__init__.py").write_text("import sys\nTRACED = sys.gettrace() is not None\n")
    rc = tmp_path / ".coveragerc"
    rc.write_text(f"[run]\nsource_pkgs = measured\ndata_file = {tmp_path / '.coverage'}\n")
    env = {**os.environ, "COVERAGE_PROCESS_START": str(rc), "PYTHONPATH": os.pathsep.join([str(SITE), str(tmp_path)])}
    env.pop("COVERAGE_PROCESS_CONFIG", None)
    done = subprocess.run(
        [sys.executable, "-c", "import measured; print(measured.TRACED)"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "True"
