"""Spawning vehicle agents: one OS process per CAV (`process`) or many per worker (`pooled`).

Both placements run the same `vehicle_agent.node.AgentNode`; each agent has its own identity, keys
and liveliness token (a pool worker's agents share its Zenoh session). A child's stdin is its
lifeline: the harness holds the write end, so when the harness dies (even by SIGKILL) the pipe
closes and the child shuts down -- no orphans, no held ports.
Children are started with `subprocess` (fork+exec), never a bare fork: a forked Zenoh process hangs.
`pool_cmd` replaces the local interpreter for pool workers, e.g. `ssh hostB /opt/ecoramp/.venv/bin/ecoramp
agent`: ssh carries the same stdin lifeline, so remote workers are driven and reaped like local ones. Such
a command gets its config as `--config-b64` (URL-safe base64 of the JSON): ssh joins its arguments and the
remote shell splits them again, which would break a JSON argument apart.
"""

from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from messages.errors import RunFailure, UserError

from .interrupts import signals_held

PLACEMENTS = ("process", "pooled")
STOP_GRACE_S = 3.0  # s; then SIGKILL
POOL_WORKERS = 2  # workers for `pooled`: one per core of the target machine


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    # Agents are tiny: keep BLAS from spawning a thread per core in each of them.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = "1"
    return env


class AgentSpawner:
    """Starts and stops agents for a run. `agent_args` is the shared JSON config of every agent."""

    def __init__(self, placement: str, agent_args: dict, log_dir: Path, workers: int = POOL_WORKERS,
                 pool_cmd: list[str] | None = None):
        if placement not in PLACEMENTS:
            raise UserError("placement", f"one of {', '.join(PLACEMENTS)}", placement)
        self.placement = placement
        self.agent_args = agent_args
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._procs: dict[str, subprocess.Popen] = {}  # vid -> process (process placement)
        self._workers: list[subprocess.Popen] = []
        self._where: dict[str, int] = {}  # vid -> worker index (pooled)
        self._stopping: list[subprocess.Popen] = []  # stopped, not yet reaped
        self.spawned = 0
        self._log = open(self.log_dir / "agents.log", "ab")
        self._custom = bool(pool_cmd)
        self._base = list(pool_cmd) if pool_cmd else [sys.executable, "-m", "vehicle_agent.process"]
        self.worker_names = [f"w{i}" for i in range(max(1, workers))] if placement == "pooled" else []

    def start(self) -> None:
        """Start the pool workers (pooled placement). Apart from __init__, so that the caller holds
        the spawner before any child exists: whatever stops the start, close() then stops them."""
        for name in self.worker_names[len(self._workers):]:
            with signals_held():  # a Ctrl-C in Popen would leave a child we never knew of
                self._workers.append(self._popen(["--pool", name]))

    def command(self, extra: list[str]) -> list[str]:
        """The command line of one child (`extra`: `--vid VID` or `--pool NAME`)."""
        conf = json.dumps(self.agent_args)
        if self._custom:  # shell-safe through ssh (see the module docstring)
            return [*self._base, "--config-b64", base64.urlsafe_b64encode(conf.encode()).decode(), "--lifeline", *extra]
        return [*self._base, "--config-json", conf, "--lifeline", *extra]

    def _popen(self, extra: list[str]) -> subprocess.Popen:
        try:
            return subprocess.Popen(self.command(extra), stdin=subprocess.PIPE, stdout=self._log, stderr=self._log,
                                    env=_child_env())
        except OSError as exc:  # not found, not executable
            if self._custom:
                raise UserError("--opt pool_cmd", "a command that can be started", f"{self._base[0]}: {exc.strerror}") from None
            raise

    def spawn(self, vid: str) -> None:
        if self.placement == "pooled" and not self._workers:
            raise RuntimeError("AgentSpawner.spawn: the pool workers are not started (call start() first)")
        self.spawned += 1
        if self.placement == "process":
            with signals_held():  # a Ctrl-C in Popen would leave a child we never knew of
                self._procs[vid] = self._popen(["--vid", vid])
            return
        # Least-loaded worker; ties to the lowest index, so placement is deterministic.
        loads = [0] * len(self._workers)
        for w in self._where.values():
            loads[w] += 1
        w = loads.index(min(loads))
        self._where[vid] = w
        self._send(w, f"spawn {vid}")

    def worker_of(self, vid: str) -> str | None:
        """The pool worker hosting an agent (pooled), else None."""
        w = self._where.get(vid)
        return None if w is None else self.worker_names[w]

    def stop(self, vid: str) -> None:
        if self.placement == "process":
            p = self._procs.get(vid)
            if p is not None:  # in _stopping before out of _procs: a Ctrl-C between finds it in one
                self._stopping.append(p)
                del self._procs[vid]
                _close_stdin(p)  # the agent exits on EOF; reaped in reap()
            return
        w = self._where.pop(vid, None)
        if w is not None:
            self._send(w, f"stop {vid}")

    def kill(self, vid: str, sig: int = signal.SIGKILL) -> int | None:
        """Kill one agent's process (robustness tests). Returns its pid."""
        p = self._procs.get(vid)
        if p is None:
            return None
        p.send_signal(sig)
        return p.pid

    def pid(self, vid: str) -> int | None:
        p = self._procs.get(vid)
        return p.pid if p is not None else None

    def pids(self) -> list[int]:
        return [p.pid for p in list(self._procs.values()) + self._workers + self._stopping]

    def reap(self) -> None:
        """Collect children that have exited; cheap, called every step."""
        self._stopping = [p for p in self._stopping if p.poll() is None]

    def dead(self) -> list[str]:
        """Agents whose process (or pool worker) has exited although the harness did not stop them."""
        gone = [v for v, w in self._where.items() if self._workers[w].poll() is not None]
        return sorted(gone + [v for v, p in self._procs.items() if p.poll() is not None])

    def close(self) -> None:
        """Stop every child: EOF first, then SIGTERM, then SIGKILL."""
        procs = list(self._procs.values()) + self._workers + self._stopping
        for p in procs:
            _close_stdin(p)
        deadline = time.monotonic() + STOP_GRACE_S
        for p in procs:
            try:
                p.wait(timeout=max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self._procs.clear()
        self._workers.clear()
        self._stopping = []
        self._log.close()

    def _send(self, w: int, line: str) -> None:
        p = self._workers[w]
        assert p.stdin is not None
        try:
            p.stdin.write((line + "\n").encode())
            p.stdin.flush()
        except (BrokenPipeError, OSError):
            raise RunFailure(f"pool worker {self.worker_names[w]} (pid {p.pid}) exited (code {p.poll()}); "
                             f"see {self._log.name}") from None


def _close_stdin(p: subprocess.Popen) -> None:
    try:
        if p.stdin and not p.stdin.closed:
            p.stdin.close()
    except (BrokenPipeError, OSError):
        pass
