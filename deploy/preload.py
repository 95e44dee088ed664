"""What the fork server (`risnoma.deploy.forkserver`) imports before it forks any role.

Imported only there, after the modules of the roles it will fork (`ForkServer.start`): it loads
torch, tensordict and torchrl, so that their pages are shared by every role of the host; it
computes the default room's distance maps (`Geometry.all_geodesics`, cached per layout, ~0.25 s),
which the learner's evaluator and every actor would otherwise each compute on `up`'s critical
path (a room of another layout computes its own, as before); then it freezes the garbage
collector's view of them (`gc.freeze`: a collection in a role never writes to those objects, so
their pages stay shared), and makes the server ignore SIGTERM (unless started with
`ignore_sigterm=False`, as a pool's is): a stop signal to `up`'s process group is `up`'s to hand
on, one role at a time (a server that died of it would send every role its parent-death SIGTERM at
once, on top of `up`'s own).

Nothing here starts a thread, opens a session or touches CUDA: a fork must find only the main thread.
"""

from __future__ import annotations

import gc
import os
import signal

import setproctitle
import tensordict  # noqa: F401
import torch  # noqa: F401
import torchrl  # noqa: F401

from risnoma.actors.room.geometry import Geometry
from risnoma.deploy.forkserver import KEEP_SIGTERM, TITLE
from risnoma.policy.room_config import RoomConfig

Geometry(RoomConfig()).all_geodesics()

if os.environ.pop(KEEP_SIGTERM, "0") != "1":
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
setproctitle.setproctitle(os.environ.pop(TITLE, "risnoma fork-server"))
gc.collect()
gc.freeze()
