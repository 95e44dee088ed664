"""What every role process does first: threads, logging with its role and id, stop signals."""

from __future__ import annotations

import faulthandler
import logging
import os
import signal
import sys
import threading
import types

log = logging.getLogger(__name__)

# Each role's promise to stop: seconds from its first SIGINT/SIGTERM until, still running, it
# writes every thread's stack to its log and exits 1. `risnoma up` waits this long plus
# STOP_GRACE_S before it SIGKILLs a child (the learner's includes its final evaluation).
STOP_DEADLINE_S: dict[str, float] = {
    "router": 10.0,
    "recorder": 25.0,
    "actor": 25.0,
    "predictor": 45.0,
    "replay": 45.0,
    "learner": 150.0,
}
STOP_GRACE_S = 15.0


def setup_process(role: str, ident: str, threads: int = 1, stop_deadline_s: float | None = None) -> threading.Event:
    """Limit torch threads, log ``role/id`` on every line, and turn SIGINT/SIGTERM into an Event.

    The first SIGINT or SIGTERM sets the returned event so the role can finish cleanly (close
    files, undeclare, say goodbye); a second one exits at once with status 130. SIGUSR1 prints
    every thread's Python stack to stderr (for a process that seems stuck).

    Args:
        role: the role name (``actor``, ``replay``, ...).
        ident: this process's id within its role.
        threads: torch intra-op and inter-op threads (the processes of one machine share its cores: keep it 1);
            0 leaves torch alone and unimported (the router needs none).
        stop_deadline_s: a service's promise to stop: if it is still running this long after the
            first SIGINT/SIGTERM, every thread's stack goes to stderr (its log) and it exits
            with status 1 (faulthandler.dump_traceback_later). None: no deadline.

    Returns:
        The stop event.
    """
    if threads > 0:
        import torch

        torch.set_num_threads(threads)
        try:
            torch.set_num_interop_threads(threads)
        except RuntimeError:  # only allowed once per process, before any inter-op work
            pass
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=threads)  # numpy's and scipy's BLAS pools too
    logging.basicConfig(
        level=os.environ.get("RISNOMA_LOG", "INFO").upper(),
        format=f"%(asctime)s {role}/{ident} %(levelname)s %(name)s: %(message)s",
        force=True,
    )
    stop = threading.Event()

    def _on_signal(signum: int, _frame: types.FrameType | None) -> None:
        if stop.is_set():
            os._exit(130)
        stop.set()
        log.info("%s received, stopping (send it again to exit at once)", signal.Signals(signum).name)
        if stop_deadline_s is not None and stderr_is_a_file:
            faulthandler.dump_traceback_later(stop_deadline_s, exit=True)

    try:  # faulthandler writes to a real file descriptor (not to pytest's captured stderr)
        sys.stderr.fileno()
        stderr_is_a_file = True
    except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation is an OSError
        stderr_is_a_file = False
    if threading.current_thread() is threading.main_thread():
        if stderr_is_a_file:
            faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 PID`: every thread's stack
        signal.signal(signal.SIGINT, _on_signal)
        signal.signal(signal.SIGTERM, _on_signal)
    else:
        log.warning("not on the main thread: SIGINT/SIGTERM handlers not installed")
    return stop
