"""`risnoma up --ray ADDRESS|auto`: the roles placed on a Ray cluster; Zenoh stays the data path.

Ray is the engine that puts a process on a node, nothing more: every role (replay, learner,
predictor, actors) is still `python -m risnoma.deploy.cli <role> ...`, started by a small Ray
actor (`RoleProcess`, zero CPUs) on the node Ray picks, and `up`'s supervisor keeps its rules:
the same ordered start (liveliness) and stop, one SIGTERM per incarnation, restart with back-off
(up's rules, not Ray's: Ray would restart the wrapper, not the role). The router and the recorder
stay on `up`'s own node, the one every role can reach. Placement:

- replay and predictor: `up`'s node (node affinity);
- learner: one GPU when the cluster has one (then wherever the GPU is), else `up`'s node;
- actors: spread over the nodes (`SPREAD`), only on nodes that offer the custom resource
  `--ray-actor-resource NAME` when it is given (one unit each).

What a role reads and writes on its node travels through its wrapper: the configuration file is
shipped to the node, and the role's log and status file are copied back into the run folder about
once a second (and at its exit), so the live view and the summary read the same files as on one
machine. A learner placed on another node keeps its checkpoint there (its `--out` path).
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

log = logging.getLogger("risnoma.up")
SYNC_EVERY_S = 1.0
LOOPBACK = "127.0.0.1"  # where `--ray auto` starts a cluster when none runs


def _ray() -> Any:
    try:
        import ray
    except ModuleNotFoundError:
        raise RuntimeError("--ray needs Ray: pip install 'risnoma[ray]'") from None
    return ray


def _local_cluster_on_loopback() -> None:
    """Make the local cluster `ray.init` is about to start bind 127.0.0.1, not the machine's network
    address. Ray (2.61) takes the network address for a local cluster and rewrites 127.0.0.1 to it
    (`ray._private.services.resolve_ip_for_localhost`) unless `RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`,
    an environment variable Ray reads once, when it is imported (`ray_constants.ENABLE_RAY_CLUSTER`):
    set here for the processes the cluster starts, and on the constant for this one."""
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    from ray._private import ray_constants

    ray_constants.ENABLE_RAY_CLUSTER = False


class _RoleProcess:
    """Runs one role's command on its node (the body of the Ray actor)."""

    def start(
        self, cmd: list[str], env: dict[str, str], files: dict[str, bytes], name: str, run: str, nice: int, idle: bool
    ) -> tuple[int, str]:
        import tempfile

        import ray

        from risnoma.deploy.supervisor import child_setup

        self.dir = Path(tempfile.gettempdir()) / "risnoma-ray" / run / name
        self.dir.mkdir(parents=True, exist_ok=True)
        for flag, data in files.items():  # a file the driver's host has: written here, the flag pointed at it
            path = self.dir / f"{flag.strip('-')}{Path(cmd[cmd.index(flag) + 1]).suffix}"
            path.write_bytes(data)
            cmd[cmd.index(flag) + 1] = str(path)
        self.status = None
        if "--status-file" in cmd:
            self.status = self.dir / "status.json"
            cmd[cmd.index("--status-file") + 1] = str(self.status)
        self.log = self.dir / "role.log"
        out = open(self.log, "ab")
        cmd = [sys.executable, *cmd[1:]]  # this node's Python, not the driver's path to its own
        self.proc = subprocess.Popen(
            cmd,
            stdout=out,
            stderr=subprocess.STDOUT,
            env={**os.environ, **env},
            cwd=self.dir,
            preexec_fn=child_setup(nice, idle),
        )
        out.close()
        return self.proc.pid, ray.util.get_node_ip_address()

    def poll(self) -> int | None:
        return self.proc.poll()

    def wait(self, timeout_s: float) -> int | None:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def sync(self, offset: int) -> tuple[bytes, bytes | None]:
        """The log from `offset` on (at most 4 MiB) and the status file's bytes (None before the first)."""
        with open(self.log, "rb") as f:
            f.seek(offset)
            chunk = f.read(4 << 20)
        status = self.status.read_bytes() if self.status is not None and self.status.exists() else None
        return chunk, status


class RayProcess:
    """What `Child` holds for a role placed by Ray: the `subprocess.Popen` calls it uses (`pid`,
    `poll`, `wait`, `returncode`) plus `signal_group`, answered by the remote wrapper."""

    def __init__(self, actor: Any, pid: int, node_ip: str, log_path: Path, status_path: Path | None) -> None:
        self.actor, self.pid, self.node_ip = actor, pid, node_ip
        self.log_path, self.status_path = log_path, status_path
        self.returncode: int | None = None
        self._offset, self._synced = 0, 0.0

    def _sync(self, force: bool = False) -> None:
        if not force and time.monotonic() - self._synced < SYNC_EVERY_S:
            return
        ray = _ray()
        self._synced = time.monotonic()
        try:
            while True:
                chunk, status = ray.get(self.actor.sync.remote(self._offset), timeout=30)
                if chunk:
                    with open(self.log_path, "ab") as f:
                        f.write(chunk)
                    self._offset += len(chunk)
                if len(chunk) < 4 << 20:
                    break
        except Exception as exc:  # the node went away: the role is gone with it
            log.warning("could not copy back %s: %s", self.log_path.name, exc)
            return
        if status is not None and self.status_path is not None:
            tmp = self.status_path.with_suffix(".ray-tmp")
            self.status_path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_bytes(status)
            os.replace(tmp, self.status_path)

    def _finished(self, code: int) -> int:
        self.returncode = code
        self._sync(force=True)
        try:
            _ray().kill(self.actor)
        except Exception:
            pass
        return code

    def poll(self) -> int | None:
        if self.returncode is not None:
            return self.returncode
        try:
            code = _ray().get(self.actor.poll.remote(), timeout=30)
        except Exception as exc:  # the wrapper (or its node) died: the role died with it (PDEATHSIG)
            log.warning("lost the Ray actor of %s: %s", self.log_path.name, exc)
            self.returncode = -signal.SIGKILL
            return self.returncode
        self._sync()
        return None if code is None else self._finished(code)

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            code = self.poll()
            if code is not None:
                return code
            left = 5.0 if deadline is None else min(5.0, deadline - time.monotonic())
            if left <= 0:
                raise subprocess.TimeoutExpired("ray role", timeout or 0)
            try:
                code = _ray().get(self.actor.wait.remote(left), timeout=left + 30)
            except Exception:
                code = None
            if code is not None:
                return self._finished(code)

    def signal_group(self, sig: int) -> None:
        try:
            _ray().get(self.actor.signal.remote(sig), timeout=30)
        except Exception as exc:
            log.warning("could not signal %s: %s", self.log_path.name, exc)


class RayLauncher:
    """Starts children on a Ray cluster (see the module docstring)."""

    def __init__(self, address: str, run: str, actor_resource: str | None = None, home_ip: str = "") -> None:
        ray = _ray()
        started = time.monotonic()
        if address == "auto":  # a running cluster, else a local one started here
            try:
                ray.init(address="auto", include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
            except ConnectionError:  # no cluster running: one of this host alone, on loopback
                _local_cluster_on_loopback()
                ray.init(
                    _node_ip_address=LOOPBACK,
                    include_dashboard=False,
                    log_to_driver=False,
                    logging_level=logging.WARNING,
                )
        else:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
        self.connect_s = time.monotonic() - started
        self.run, self.actor_resource = run, actor_resource
        # `up`'s node (router, recorder; replay and predictor go there too): the one with the
        # router's address when given, else the node this driver attached to.
        alive = [n for n in ray.nodes() if n.get("Alive")]
        if home_ip:
            home = next((n for n in alive if n["NodeManagerAddress"] == home_ip), None)
            if home is None:
                raise RuntimeError(
                    f"no node of the Ray cluster has the address {home_ip} (--router-host); "
                    f"its nodes: {sorted(n['NodeManagerAddress'] for n in alive)}"
                )
            self.node_id, self.node_ip = home["NodeID"], home_ip
        else:
            self.node_id = ray.get_runtime_context().get_node_id()
            self.node_ip = next(n["NodeManagerAddress"] for n in alive if n["NodeID"] == self.node_id)
        resources = ray.cluster_resources()
        self.gpus = int(resources.get("GPU", 0))
        if actor_resource and resources.get(actor_resource, 0) < 1:
            raise RuntimeError(
                f"no node of the Ray cluster offers the resource {actor_resource!r} "
                f"(--ray-actor-resource); the cluster has {sorted(resources)}"
            )
        self.nodes = [n["NodeManagerAddress"] for n in alive]
        self._cls = ray.remote(num_cpus=0, max_restarts=0)(_RoleProcess)
        log.info(
            "Ray: %d node(s) %s, %d GPU(s), connected in %.1f s", len(self.nodes), self.nodes, self.gpus, self.connect_s
        )

    def placement(self, role: str) -> dict[str, Any]:
        """The Ray options of one role's wrapper."""
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        # Hard affinity: Ray 2.61 placed a zero-CPU actor with soft affinity on another node of an idle cluster.
        here = NodeAffinitySchedulingStrategy(self.node_id, soft=False)
        if role == "actor":
            options: dict[str, Any] = {"scheduling_strategy": "SPREAD"}
            if self.actor_resource:
                options["resources"] = {self.actor_resource: 1}
            return options
        if role == "learner" and self.gpus:
            return {"num_gpus": 1}
        return {"scheduling_strategy": here}

    def launch(self, child: Any, cmd: list[str], env: dict[str, str], status_path: Path | None) -> RayProcess:
        ray = _ray()
        files = {}
        if "--config" in cmd:
            files["--config"] = Path(cmd[cmd.index("--config") + 1]).read_bytes()
        actor = self._cls.options(name=None, **self.placement(child.role)).remote()
        pid, node_ip = ray.get(
            actor.start.remote(cmd, env, files, f"{child.name}.{child.incarnation}", self.run, child.nice, child.idle),
            timeout=300,
        )
        child.node = node_ip
        log.info("placed %s on %s (pid %d there)", child.name, node_ip, pid)
        return RayProcess(actor, pid, node_ip, child.log_path, status_path)

    def close(self) -> None:
        ray = _ray()
        if ray.is_initialized():
            ray.shutdown()


__all__ = ["RayLauncher", "RayProcess"]
