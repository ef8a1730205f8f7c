"""Glue between a run and its Rerun recording (`sim_harness.recording.Recorder`), written by a
separate process so that recording stays off the simulation's critical path.

The harness records the truth: road and zones, every vehicle every step (position, speed,
acceleration, the applied command, control mode, gap), the ramp meter, command ages and -- for the
closed loop -- the fate of every command on the downlink. The RSU process records what it believed
and decided into `rsu.rrd` under the same recording id; the viewer opens both as one recording.

Split (libsumo holds the GIL, so a thread would not help):
- parent (`RunRecorder`, in the harness): per step, keeps references to the frame's arrays, the
  strategy's annotations, meter changes and drained V2X fates; every `BATCH_STEPS` steps it packs
  them (one float block, one pickle) and writes them to a pipe without blocking (a backlog holds
  what the pipe cannot take yet, e.g. while the writer imports rerun). It never imports rerun.
- child (`_writer_main`, a fresh `python -c` started with subprocess: no fork, the harness may
  hold Zenoh sessions; and unlike multiprocessing's "spawn" it does not re-run the harness's
  `__main__` script, which breaks scripts without a main guard): imports rerun, builds the
  static part (lane shapes, zones), replays the steps into the same `Recorder` calls the
  in-process recorder made -- so the file's content is identical -- and closes the file (footer)
  on end of input: the parent's close() OR its death. It never takes SIGINT or SIGTERM (blocked
  from birth: it inherits the mask the harness holds while starting it), so Ctrl-C, or a SIGTERM
  to the whole process group (`timeout`, a job scheduler), reaches only the harness, which then
  closes the pipe normally and the file holds every finished step. It runs at lower priority
  (nice +10, SCHED_BATCH): on a busy machine the simulation keeps the core and the writer
  catches up at the end.
- errors: the child reports its exception on a status pipe and exits; the parent raises it, with
  the child's message, at the next batch or at close(). A writer that dies silently or stops
  reading for `WRITER_TIMEOUT_S` raises instead of hanging.
"""

from __future__ import annotations

import atexit
import builtins
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import time
from collections import deque
from contextlib import contextmanager
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from messages.errors import RunFailure

from .demand import ORIGIN_MAIN
from .interrupts import signals_held
from .network import E_MAIN_ACC, E_MAIN_DOWN, E_MAIN_UP, E_RAMP, E_RAMP_END

RECORDING_FILE = "recording.rrd"
RSU_RECORDING_FILE = "rsu.rrd"
ZONE_SAMPLE_M = 10.0  # m between points of a zone outline on the map
BATCH_STEPS = 25  # steps per message to the writer (2.5 s at 0.1 s; ~9 kB per step at 150 vehicles)
PIPE_BYTES = 1 << 20  # requested pipe capacity (Linux default maximum for unprivileged processes)
WRITER_TIMEOUT_S = 120.0  # s without progress from the writer (not reading, not finishing) = failure
WRITER_NICE = 10  # nice increment of the writer process (0 = same priority as the harness)
ID_SEP = "\x00"  # joins a step's vehicle ids (SUMO ids are XML attribute values: never NUL)
_FLOATS = 6  # per vehicle and step: x, y, s, speed, accel, leader_gap


def lane_shapes(net_file: Path) -> list[tuple[str, np.ndarray]]:
    """Every non-internal lane of the SUMO network as (lane id, (k, 2) xy), read with sumolib."""
    import sumolib  # noqa: PLC0415

    net = sumolib.net.readNet(str(net_file), withInternal=False)
    out = []
    for edge in sorted(net.getEdges(), key=lambda e: e.getID()):
        for lane in edge.getLanes():
            out.append((lane.getID(), np.asarray(lane.getShape(), dtype=float)))
    return out


def _along(shapes: dict[str, np.ndarray], offsets: dict[str, float], route: list[tuple[str, int]],
           s0: float, s1: float) -> np.ndarray:
    """The map polyline of path coordinates [s0, s1] along `route` [(edge, lane index)]."""
    pts = []
    for edge, lane in route:
        shape = shapes.get(f"{edge}_{lane}")
        if shape is None or edge not in offsets:
            continue
        seg = np.r_[0.0, np.cumsum(np.hypot(*np.diff(shape, axis=0).T))]
        lo, hi = max(s0 - offsets[edge], 0.0), min(s1 - offsets[edge], seg[-1])
        if hi <= lo:
            continue
        d = np.r_[np.arange(lo, hi, ZONE_SAMPLE_M), hi]
        pts.append(np.c_[np.interp(d, seg, shape[:, 0]), np.interp(d, seg, shape[:, 1])])
    return np.concatenate(pts) if pts else np.zeros((0, 2))


def _static_spec(ctx, world) -> dict[str, Any]:
    """What the writer needs for the static part, as plain picklable values."""
    net = world.network
    z = ctx.scenario.zones
    ramp_route = [(E_RAMP, 0), (E_RAMP_END, 0), (E_MAIN_ACC, 0)]
    main_route = [(E_MAIN_UP, 0), (E_MAIN_ACC, 1), (E_MAIN_DOWN, 0)]
    zone_s = {
        "ramp_buffer": tuple(z.ramp_buffer),
        "ramp_control": tuple(z.ramp_control),
        "main_buffer_max": (z.main_control[0] - z.main_buffer_max_m, z.main_control[0]),
        "main_control": tuple(z.main_control),
        "merging_area": tuple(z.merging_area),
    }
    routes = {"ramp_buffer": ramp_route, "ramp_control": ramp_route, "main_buffer_max": main_route,
              "main_control": main_route, "merging_area": ramp_route}
    return {"path": str(Path(ctx.out_dir) / RECORDING_FILE), "run_id": ctx.run_id,
            "net_file": str(net.net_file), "offsets": dict(net.offsets), "zone_s": zone_s,
            "routes": routes, "params": ctx.scenario.to_dict()}


# ------------------------------------------------------------------------------------------ child


def _log_static(rec, spec: dict[str, Any]) -> None:
    shapes = dict(lane_shapes(Path(spec["net_file"])))
    zone_s = spec["zone_s"]
    zones = {name: _along(shapes, spec["offsets"], spec["routes"][name], *zone_s[name]) for name in zone_s}
    rec.log_static(list(shapes.items()), zones, zone_s, spec["params"])


def _replay(rec, meta: list[tuple], floats: np.ndarray, origins: np.ndarray) -> None:
    """One batch into the Recorder: exactly the calls the in-process recorder made per step."""
    fo = oo = 0
    for step, t, n, ids_joined, ann, meter, v2x in meta:
        x, y, s, speed, accel, leader_gap = floats[fo:fo + _FLOATS * n].reshape(_FLOATS, n)
        org = origins[oo:oo + n]
        fo += _FLOATS * n
        oo += n
        ids = ids_joined.split(ID_SEP) if n else []
        origin = np.where(org == ORIGIN_MAIN, "mainline", "ramp")
        if ann:
            mode = np.array([ann.get(v, {}).get("mode", "sumo") for v in ids], dtype=object)
            cmd = np.array([ann.get(v, {}).get("cmd_accel", np.nan) for v in ids], dtype=float)
        else:  # SUMO drives everyone (baselines)
            mode, cmd = np.full(n, "sumo", dtype=object), np.full(n, np.nan)
        gap = np.where(leader_gap >= 0, leader_gap, np.nan)
        rec.log_step(step, t, ids, origin, x, y, s, speed, accel, mode, cmd, gap, org == ORIGIN_MAIN)
        ages = [(v, a["cmd_age_s"]) for v, a in (ann or {}).items() if a.get("cmd_age_s", -1.0) >= 0]
        if ages:
            rec.log_cmd_age(step, t, [v for v, _ in ages], np.array([a for _, a in ages]))
        if meter is not None:
            rec.log_meter(step, t, *meter)
        for kind, vid, seq, sent_t, delivered_t in v2x or ():
            rec.log_v2x(step, t, kind, vid, seq, sent_t, delivered_t, delivered_t is None)


# exit_process: the file is complete once the report is sent; interpreter teardown with rerun loaded
# costs ~0.1 s more that the harness would wait for
_BOOT = ("import sys; from messages.cli import exit_process; from sim_harness.run_recording import _writer_main; "
         "exit_process(_writer_main(int(sys.argv[1]), int(sys.argv[2])))")
_PROJECT_ROOT = Path(__file__).resolve().parents[1]


def _frame(payload: bytes) -> bytes:
    """multiprocessing's framing (the child reads with Connection.recv_bytes)."""
    return struct.pack("!i", len(payload)) + payload


def _yield_to_harness() -> None:
    """Lower this process's CPU priority (before rerun starts its threads, which inherit it):
    on a busy machine the harness, not the writer, gets the core; the writer catches up on
    the backlog later. SCHED_BATCH also stops its wake-ups from preempting the harness."""
    try:
        os.nice(WRITER_NICE)
    except (AttributeError, OSError):
        pass
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except (AttributeError, OSError):
        pass


def _writer_main(data_fd: int, status_fd: int) -> int:
    """The writer process: the static spec, then batches from `data_fd` until end of input, then
    the file's footer. Reports ("ok", stats) or ("error", type name, message, traceback) on
    `status_fd`. Returns the exit code (0 ok, 1 error)."""
    for sig in (signal.SIGINT, signal.SIGTERM):  # the harness's to handle (blocked from birth anyway)
        signal.signal(sig, signal.SIG_IGN)
    _yield_to_harness()
    data = Connection(data_fd, writable=False)
    status = Connection(status_fd, readable=False)
    report: tuple = ("ok", {})
    t0 = time.perf_counter()
    try:
        spec = pickle.loads(data.recv_bytes())
        from .recording import Recorder  # noqa: PLC0415  (rerun is imported here, not in the harness)

        rec = Recorder(Path(spec["path"]), spec["run_id"])
        try:
            _log_static(rec, spec)
            steps, busy = 0, 0.0
            t_ready = time.perf_counter()
            while True:
                try:
                    meta, floats, origins = pickle.loads(data.recv_bytes())
                except (EOFError, OSError):  # the harness closed the pipe or died (a torn batch is dropped)
                    break
                t = time.perf_counter()
                _replay(rec, meta, floats, origins)
                busy += time.perf_counter() - t
                steps += len(meta)
            t_eof = time.perf_counter()
        finally:
            rec.close()
        report = ("ok", {"steps": steps, "flushes": rec.n_flushes, "startup_s": t_ready - t0, "replay_s": busy,
                         "idle_s": t_eof - t_ready - busy, "close_s": time.perf_counter() - t_eof})
    except BaseException as exc:  # noqa: BLE001  (everything goes back to the harness)
        import traceback  # noqa: PLC0415

        report = ("error", type(exc).__name__, str(exc), traceback.format_exc())
    try:
        status.send(report)
    except OSError:  # the harness is gone
        pass
    return 0 if report[0] == "ok" else 1


# ----------------------------------------------------------------------------------------- parent


class RecordingWriterError(RunFailure):
    """The writer process failed: died, stopped making progress, or could not write (an OSError)."""


def _child_exception(report: tuple) -> BaseException:
    """The child's exception, rebuilt as the same built-in type where there is one."""
    _, name, message, tb = report
    if name is None:  # the harness's own finding
        return RecordingWriterError(message)
    cls = getattr(builtins, name, None)
    exc: BaseException
    try:
        exc = cls(message) if isinstance(cls, type) and issubclass(cls, Exception) else None
    except Exception:  # noqa: BLE001
        exc = None
    if exc is None or isinstance(exc, OSError):  # a disk or file problem, not a bug: one line for the user
        exc = RecordingWriterError(f"the recording writer failed: {name}: {message}")
    exc.add_note(f"raised in the recording writer process:\n{tb.rstrip()}")
    return exc


@contextmanager
def _interrupts_blocked():
    """SIGINT and SIGTERM blocked in this thread (the one that forks) while the writer is started:
    the mask survives fork and exec, so the child never takes them, from its first instruction on.
    Our own process still takes them (another thread's C handler, or this one's when the block
    ends): ignoring them instead, as before, lost a Ctrl-C that came meanwhile."""
    held = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


class RunRecorder:
    """The harness's part of a run's recording, written by a separate writer process."""

    def __init__(self, ctx, world):
        spec = _frame(pickle.dumps(_static_spec(ctx, world), protocol=pickle.HIGHEST_PROTOCOL))
        data_r, data_w = os.pipe()
        status_r, status_w = os.pipe()
        try:
            import fcntl  # noqa: PLC0415

            fcntl.fcntl(data_w, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        except (ImportError, AttributeError, OSError):  # smaller pipe: the backlog absorbs more
            pass
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_PROJECT_ROOT), env.get("PYTHONPATH")) if p)
        try:
            # a Ctrl-C meanwhile raises here (in Popen or as the block ends): the pipes close below, and
            # the writer, at end of input, exits
            with _interrupts_blocked():
                self._proc = subprocess.Popen(
                    [sys.executable, "-c", _BOOT, str(data_r), str(status_w)],
                    pass_fds=(data_r, status_w), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, env=env,
                )
        except BaseException:
            for fd in (data_r, data_w, status_r, status_w):
                os.close(fd)
            raise
        os.close(data_r)
        os.close(status_w)  # our copy: the child's exit then reads as EOF on the status pipe
        self._fd = data_w
        self._status = Connection(status_r, writable=False)
        self._backlog: deque[memoryview] = deque([memoryview(spec)])
        self._meta: list[tuple] = []
        self._floats: list[np.ndarray] = []
        self._origins: list[np.ndarray] = []
        self._meter_state = None
        self._failed = False
        self._closed = False
        self.stats: dict[str, Any] = {}
        os.set_blocking(self._fd, False)
        atexit.register(self._at_exit)
        self._pump(block=False)

    @property
    def pid(self) -> int:
        """Process id of the writer."""
        return self._proc.pid

    def log_step(self, world, strategy) -> None:
        """Keep this step's truth, annotations, meter change and V2X fates for the writer."""
        if self._closed or self._failed:
            return
        f = world.frame
        meter = None
        state = getattr(world, "meter_state", None)
        if state is not None and state != self._meter_state:
            meter = (state, getattr(getattr(strategy, "meter", None), "rate", None))
            self._meter_state = state
        drain = getattr(strategy, "drain_v2x", None)
        v2x = drain(int(f.step)) if drain is not None else None
        ann = getattr(world, "frame_annotations", None) or None  # a fresh dict per step: safe to hold
        self._meta.append((int(f.step), float(f.t), len(f.ids), ID_SEP.join(f.ids), ann, meter, v2x or None))
        self._floats += (f.x, f.y, f.s, f.speed, f.accel, f.leader_gap)
        self._origins.append(f.origin)
        if len(self._meta) >= BATCH_STEPS:
            self._ship()

    def close(self) -> None:
        """Send what is left, close the pipe (end of input) and wait for the writer to finish the
        file. Raises the writer's error if it failed and that has not been raised yet."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self._at_exit)
        try:
            if not self._failed:
                if self._meta:
                    self._pack()
                self._pump(block=True)
        finally:
            self._backlog.clear()
            os.close(self._fd)
            report = self._wait_report()
            try:
                self._proc.wait(timeout=WRITER_TIMEOUT_S)
            except subprocess.TimeoutExpired:  # never outlive the run
                self._proc.kill()
                self._proc.wait()
            self._status.close()
        if report is not None and not self._failed:
            self._raise(report)

    # -- internals ---------------------------------------------------------------------------
    def _ship(self) -> None:
        self._check()
        self._pack()
        self._pump(block=False)

    def _pack(self) -> None:
        payload = pickle.dumps((self._meta, np.concatenate(self._floats), np.concatenate(self._origins)),
                               protocol=pickle.HIGHEST_PROTOCOL)
        self._meta, self._floats, self._origins = [], [], []
        # multiprocessing's framing, so the child reads it with Connection.recv_bytes
        self._backlog.append(memoryview(struct.pack("!i", len(payload))))
        self._backlog.append(memoryview(payload))

    def _pump(self, block: bool) -> None:
        """Write the backlog; without `block`, only what the pipe takes now."""
        with signals_held():  # a write to the pipe must not be torn between writev and the backlog's advance
            while self._backlog:
                if block:
                    r, w, _ = select.select([self._status], [self._fd], [], WRITER_TIMEOUT_S)
                    if not (r or w):
                        self._proc.kill()
                        self._fail(RecordingWriterError(f"the recording writer read nothing for {WRITER_TIMEOUT_S:g} s"))
                    if r and not w:  # the writer reported (an error) or died: it reads no more
                        break
                try:
                    n = os.writev(self._fd, list(self._backlog)[:64])
                except BlockingIOError:
                    if block:
                        continue
                    return
                except BrokenPipeError:
                    break
                while n:
                    head = self._backlog[0]
                    if n >= len(head):
                        n -= len(head)
                        self._backlog.popleft()
                    else:
                        self._backlog[0] = head[n:]
                        n = 0
        if self._backlog:  # the writer stopped reading: its report says why
            self._check(wait=True)

    def _check(self, wait: bool = False) -> None:
        """Raise the writer's error if it has reported one (or died)."""
        if self._failed or not (wait or self._status.poll()):
            return
        report = self._wait_report()
        if report is not None:
            self._raise(report)

    def _wait_report(self) -> tuple | None:
        """The writer's report (None if it already was read); waits for it."""
        if self.stats or self._failed:
            return None
        if not self._status.poll(WRITER_TIMEOUT_S):
            self._proc.kill()
            return ("error", None, f"no report from the recording writer in {WRITER_TIMEOUT_S:g} s", "")
        try:
            report = self._status.recv()
        except EOFError:
            try:
                code = self._proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                code = None
            return ("error", None, f"the recording writer exited with code {code} without a report", "")
        if report[0] == "ok":
            self.stats = report[1] or {"steps": 0}
            return None
        return report

    def _raise(self, report: tuple) -> None:
        self._fail(_child_exception(report))

    def _fail(self, exc: BaseException) -> None:
        self._failed = True
        self._backlog.clear()
        raise exc

    def _at_exit(self) -> None:
        """The harness exits without close(): send what is left and wait for the file's footer."""
        try:
            self.close()
        except Exception:  # noqa: BLE001  (nobody left to tell)
            pass
