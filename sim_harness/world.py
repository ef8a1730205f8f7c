"""The SUMO world (libsumo): network, demand, the clock, vehicle states, actuation, truth log.

One `World` per process (libsumo is a process-wide singleton). Per step it reads every
vehicle through libsumo subscriptions (one `getAllSubscriptionResults` call), keeps the
step's columnar `Frame`, and appends it to `trajectories.parquet` in row groups, so an
interrupted run keeps every finished group. Position updates are ballistic (SUMO's
`--step-method.ballistic`): p' = p + (v + v')/2 dt, which for a commanded constant
acceleration over the step is the exact zero-order-hold integration of eq. (1).
"""

from __future__ import annotations

import functools
import io
import math
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from messages.errors import RunFailure, UserError

from .demand import ORIGIN_NAMES, ORIGIN_RAMP, Demand, generate_demand, vtype_xml, write_routes
from .network import E_MAIN_ACC, E_MAIN_DOWN, METER_TLS, Network, build_network
from .scenario import Scenario
from .sumo import import_libsumo, sumo_home, tool_path, traci_constants

LEADER_LOOKAHEAD_M = 200.0  # m: leaders farther than this are reported as none
SPEED_MODE_DEFAULT = 31  # SUMO default: all checks on
SPEED_MODE_EXACT = 0  # follow setSpeed exactly: no safe-speed, accel, decel or junction checks
LANE_CHANGE_MODE_DEFAULT = 1621  # SUMO default
LANE_CHANGE_MODE_HOLD = 513  # strategic changes only (route-forced), safety gaps respected
LANE_CHANGE_MODE_MERGE = 1365  # SUMO's own changes as by default; a requested one only avoids immediate collisions
ROW_GROUP_STEPS = 100  # steps per parquet row group (10 s at the default step)

TRAJECTORY_FILE = "trajectories.parquet"
TRIPINFO_FILE = "tripinfo.xml"
ROUTES_FILE = "demand.rou.xml"
DETECTORS_FILE = "detectors.add.xml"
SUMO_LOG_FILE = "sumo.log"
SUMO_ERROR_LOG_FILE = "sumo-warnings.log"

_OPEN_WORLD: list[World] = []

PREFLIGHT_TIMEOUT_S = 20.0  # s (wall) for a scratch sumo run

# One dead-end edge: enough for SUMO to load a vType and parse options (preflight below).
_PREFLIGHT_NET = """<net version="1.20">
    <location netOffset="0.00,0.00" convBoundary="0.00,0.00,100.00,0.00" origBoundary="0.00,0.00,100.00,0.00" projParameter="!"/>
    <edge id="e" from="a" to="b" priority="-1">
        <lane id="e_0" index="0" speed="30.00" length="100.00" shape="0.00,-1.60 100.00,-1.60"/>
    </edge>
    <junction id="a" type="dead_end" x="0.00" y="0.00" incLanes="" intLanes="" shape="0.00,0.00 0.00,-3.20"/>
    <junction id="b" type="dead_end" x="100.00" y="0.00" incLanes="e_0" intLanes="" shape="100.00,-3.20 100.00,0.00"/>
</net>
"""


def _sumo_options(scenario: Scenario, seed: int, dt: float, net: Path, routes: Path, dets: Path, out_dir: Path) -> list[str]:
    """The World's own SUMO options (the scenario's extra_args go after them)."""
    return [
        "-n", str(net),
        "-r", str(routes),
        "-a", str(dets),
        "--step-length", f"{dt}",
        "--step-method.ballistic", "true",
        "--collision.action", "warn",
        "--collision.mingap-factor", "0",
        "--collision.check-junctions", "true",
        "--time-to-teleport", f"{scenario.sumo.time_to_teleport_s:g}",
        "--seed", str(seed % 2**31),
        "--tripinfo-output", str(out_dir / TRIPINFO_FILE),
        "--tripinfo-output.write-unfinished", "true",
        "--device.emissions.probability", "1",
        "--no-step-log", "true",
        "--log", str(out_dir / SUMO_LOG_FILE),
    ]


def preflight(scenario: Scenario, sumo_extra: list[str] | tuple[str, ...] = ()) -> None:
    """What only SUMO can judge, checked before a run touches its output directory (a start that
    fails there has already truncated the previous run's files): the scenario's vType (its
    emission class), loaded by a `sumo` run on a one-edge network in a scratch directory, and the
    extra options beside the World's own (parsed only, `--save-configuration`: an unknown option,
    or one the World sets already; their files and values are the real start's to judge). SUMO
    checks an emission class's name when it reads the vType, whatever its options (a PHEMlight
    class too, --phemlight-path or not; its data files are the real start's). ~0.2 s,
    once per process and input. UserError naming the field, with SUMO's own message."""
    _preflight(scenario, (*scenario.sumo.extra_args, *sumo_extra))


@functools.lru_cache(maxsize=64)
def _preflight(scenario: Scenario, extra: tuple[str, ...]) -> None:
    try:
        sumo = str(tool_path("sumo"))
    except RuntimeError as exc:  # (a broken install: the run could not start either)
        raise RunFailure(str(exc)) from None
    with tempfile.TemporaryDirectory(prefix="ecoramp-preflight-") as tmp:
        d = Path(tmp)
        (d / "net.xml").write_text(_PREFLIGHT_NET)
        (d / "vtype.rou.xml").write_text("<routes>\n" + vtype_xml(scenario) + "</routes>\n")
        vtype = [sumo, "-n", str(d / "net.xml"), "-r", str(d / "vtype.rou.xml"), "--no-step-log", "true"]
        why = _sumo_error(vtype, d)
        if why is not None:
            field = "vehicle.emission_class" if "emission" in why.lower() else "vehicle"
            raise UserError(f"{scenario.source}: {field}", "values SUMO accepts", f"SUMO: {why}")
        if not extra:
            return
        own = _sumo_options(scenario, 0, 0.1, d / "n.xml", d / "r.xml", d / "a.xml", d)
        # (in the caller's directory, as the run: a relative path in an option stays what it is)
        why = _sumo_error([sumo, *own, *extra, "--save-configuration", str(d / "extra.sumocfg")], Path.cwd())
        if why is not None:
            raise UserError(f"{scenario.source}: sumo.extra_args", "options SUMO knows that the harness does not set",
                            f"{list(extra)}: SUMO: {why}")


def _nonempty(path: Path) -> bool:
    try:
        return path.stat().st_size > 0
    except OSError:
        return False


def _sumo_error(cmd: list[str], cwd: Path) -> str | None:
    """SUMO's error lines of a run of `cmd` (one line), or None if it ran (or was still running after
    PREFLIGHT_TIMEOUT_S: e.g. waiting on a --remote-port; not a refusal)."""
    try:
        res = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=PREFLIGHT_TIMEOUT_S,
                             env={**os.environ, "SUMO_HOME": str(sumo_home())})
    except subprocess.TimeoutExpired:
        return None
    if res.returncode == 0:
        return None
    lines = [ln.strip() for ln in (res.stderr + res.stdout).splitlines()]
    errs = [ln.removeprefix("Error: ") for ln in lines if ln and not ln.startswith(("Quitting", "Warning"))]
    return " ".join(errs) or f"exit code {res.returncode}"


@dataclass(frozen=True)
class VehicleState:
    """One vehicle now. x, y: SUMO network coordinates of the front bumper (m); s: path
    coordinate (m, 0 at the merge point); heading: rad, compass convention (0 = +y/north,
    clockwise positive); accel: SUMO's acceleration over the last step (m/s^2);
    leader_gap: bumper-to-bumper gap (m) to the same-lane leader, -1 if none within
    LEADER_LOOKAHEAD_M (leader_id None, leader_speed nan)."""

    vid: str
    origin: str  # "main" | "ramp"
    x: float
    y: float
    s: float
    edge: str
    lane: int
    speed: float
    accel: float
    heading: float
    length: float
    width: float
    leader_id: str | None
    leader_gap: float
    leader_speed: float


@dataclass
class StepEvents:
    """What one simulationStep did. collisions: ids of vehicles in a collision this step."""

    departed: list[str]
    arrived: list[str]
    collisions: list[str]
    teleports: list[str]
    collision_pairs: list[tuple[str, str]] = field(default_factory=list)


@dataclass
class Frame:
    """Columnar state of every vehicle in the network after a step (rows sorted by id)."""

    step: int
    t: float
    ids: list[str]
    idx: np.ndarray  # int64: index into Demand (vehicle number)
    origin: np.ndarray  # int8: 0 main, 1 ramp
    x: np.ndarray
    y: np.ndarray
    s: np.ndarray
    edge: np.ndarray  # int16 code into World.edge_names
    lane: np.ndarray  # int8
    speed: np.ndarray
    accel: np.ndarray
    heading: np.ndarray  # rad, compass
    leader: np.ndarray  # int64 row of the leader in this frame, -1 none
    leader_gap: np.ndarray  # m, -1 none
    leader_speed: np.ndarray  # m/s, nan none
    fuel_sumo_mg_s: np.ndarray  # SUMO's (HBEFA/PHEMlight) fuel rate

    @property
    def n(self) -> int:
        return len(self.ids)

    def row(self, vid: str) -> int:
        """Row of `vid` in this frame (KeyError if not in the network)."""
        rows = self.__dict__.get("_rows")
        if rows is None:
            rows = {v: i for i, v in enumerate(self.ids)}
            self.__dict__["_rows"] = rows
        return rows[vid]


_ANNOT_TYPES = {"str": str, "float": float, "int": int, "bool": bool}


def _leader_ids(f: Frame) -> np.ndarray:
    ids = np.asarray(f.ids + [""], dtype=object)
    return ids[np.where(f.leader >= 0, f.leader, len(f.ids))]


def _warm_arrow() -> None:
    """Import pyarrow, its parquet writer and the pandas it loads on the first object column now,
    before the step loop: imported lazily at the first flush, a Ctrl-C landing inside that import
    left half-initialised modules for the wind-up's flush (and cost a 0.2 s stall at step 100)."""
    import pyarrow as pa  # noqa: PLC0415
    import pyarrow.parquet  # noqa: F401, PLC0415

    pa.array(np.array([""], dtype=object), type=pa.string())


class _TrajectoryWriter:
    """Appends frames to a parquet file in row groups (closed cleanly on close())."""

    def __init__(self, path: Path, world: World):
        self.path = path
        self.world = world
        self.buf: list[tuple[Frame, dict[str, dict[str, Any]]]] = []
        self.writer = None
        self.schema = None
        _warm_arrow()

    def append(self, frame: Frame, annotations: dict[str, dict[str, Any]]) -> None:
        self.buf.append((frame, annotations))
        if len(self.buf) >= ROW_GROUP_STEPS:
            self.flush()

    def _schema(self):
        import pyarrow as pa  # noqa: PLC0415

        cols = [
            ("step", pa.int32()), ("t", pa.float64()), ("vid", pa.string()), ("origin", pa.string()),
            ("x", pa.float64()), ("y", pa.float64()), ("s", pa.float64()), ("edge", pa.string()),
            ("lane", pa.int8()), ("speed", pa.float64()), ("accel", pa.float64()),
            ("leader", pa.string()), ("leader_gap", pa.float64()),
        ]
        pa_types = {"str": pa.string(), "float": pa.float64(), "int": pa.int64(), "bool": pa.bool_()}
        for name, (kind, _default) in self.world.annotation_columns.items():
            cols.append((name, pa_types[kind]))
        return pa.schema(cols)

    def flush(self) -> None:
        if not self.buf:
            return
        import pyarrow as pa  # noqa: PLC0415
        import pyarrow.parquet as pq  # noqa: PLC0415

        w = self.world
        if self.writer is None:
            self.schema = self._schema()
            w._schema_frozen = True
            self.writer = pq.ParquetWriter(str(self.path), self.schema, compression="zstd")
        frames = [f for f, _ in self.buf]
        counts = [f.n for f in frames]
        idx = np.concatenate([f.idx for f in frames]) if frames else np.zeros(0, np.int64)
        data = {
            "step": np.repeat([f.step for f in frames], counts).astype(np.int32),
            "t": np.repeat([f.t for f in frames], counts).astype(np.float64),
            "vid": w._ids_obj[idx],
            "origin": np.asarray(ORIGIN_NAMES, dtype=object)[np.concatenate([f.origin for f in frames])],
            "x": np.concatenate([f.x for f in frames]),
            "y": np.concatenate([f.y for f in frames]),
            "s": np.concatenate([f.s for f in frames]),
            "edge": w._edge_obj[np.concatenate([f.edge for f in frames])],
            "lane": np.concatenate([f.lane for f in frames]).astype(np.int8),
            "speed": np.concatenate([f.speed for f in frames]),
            "accel": np.concatenate([f.accel for f in frames]),
            # same-lane leader and bumper-to-bumper gap (m); "" / -1 when none within range
            "leader": np.concatenate([_leader_ids(f) for f in frames]) if frames else np.zeros(0, object),
            "leader_gap": np.concatenate([f.leader_gap for f in frames]),
        }
        for name, (kind, default) in w.annotation_columns.items():
            col = []
            for f, ann in self.buf:
                vals = [default] * f.n
                for vid, cols in ann.items():
                    if name in cols:
                        try:
                            vals[f.row(vid)] = cols[name]
                        except KeyError:
                            pass  # annotated a vehicle that left the network meanwhile
                col.extend(vals)
            data[name] = col
        table = pa.table({k: pa.array(v, type=self.schema.field(k).type) for k, v in data.items()}, schema=self.schema)
        self.writer.write_table(table)
        self.buf.clear()

    def close(self) -> None:
        try:
            self.flush()
        finally:
            if self.writer is None:  # no step at all: still leave a valid, empty file
                import pyarrow.parquet as pq  # noqa: PLC0415

                self.schema = self._schema()
                self.writer = pq.ParquetWriter(str(self.path), self.schema, compression="zstd")
            self.writer.close()


class World:
    """The SUMO world of one run. See the module docstring; usable as a context manager."""

    def __init__(
        self,
        scenario: Scenario,
        seed: int,
        step_s: float = 0.1,
        out_dir: Path = Path("."),
        sumo_extra: list[str] | tuple[str, ...] = (),
        *,
        duration_s: float | None = None,
        demand: Demand | None = None,
        write_trajectories: bool = True,
    ):
        if _OPEN_WORLD:
            raise RuntimeError("a World is already open in this process (libsumo is a singleton); close it first")
        self.scenario = scenario
        self.seed = int(seed)
        self.dt = float(step_s)
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.t = 0.0
        self.step_index = 0
        self._ls = import_libsumo()
        self._tc = traci_constants()
        self.network: Network = build_network(scenario.network, self.out_dir / "network")
        self.demand: Demand = demand if demand is not None else generate_demand(scenario, seed, duration_s)
        self._index = self.demand.index()
        self._ids_obj = np.asarray(self.demand.ids, dtype=object)
        self.edge_names: list[str] = sorted(self.network.offsets)
        self._edge_code = {e: i for i, e in enumerate(self.edge_names)}
        self._edge_obj = np.asarray(self.edge_names, dtype=object)
        self._edge_off = np.asarray([self.network.offsets[e] for e in self.edge_names])
        routes = write_routes(self.demand, scenario, self.out_dir / ROUTES_FILE)
        dets = self._write_detectors(self.out_dir / "network" / DETECTORS_FILE)
        v = scenario.vehicle
        self.accel_max = v.accel_mps2
        self.decel_max = v.decel_mps2
        self.v_max = min(v.desired_speed_mps, scenario.network.main_speed_mps)
        self.length = v.length_m
        self.width = v.width_m
        self.min_gap = v.min_gap_m
        self.annotation_columns: dict[str, tuple[str, Any]] = {}
        self._schema_frozen = False
        self._pending_ann: dict[str, dict[str, Any]] = {}
        self.frame_annotations: dict[str, dict[str, Any]] = {}
        self.meter_state: str | None = None
        self._mode_exact: set[str] = set()
        self._mode_soft: set[str] = set()
        self._held: set[str] = set()
        self._merging: set[str] = set()  # vehicles in LANE_CHANGE_MODE_MERGE (merge_left)
        self._states: dict[str, VehicleState] | None = None
        self.closed = False
        args = ["sumo", *_sumo_options(scenario, self.seed, self.dt, self.network.net_file, routes, dets, self.out_dir),
                *scenario.sumo.extra_args, *sumo_extra]
        self.sumo_args = args
        self._redirect_stderr()
        try:
            self._ls.start(args)
        except self._ls.TraCIException as exc:  # e.g. sumo.extra_args or an emission class it does not know
            self._restore_stderr()
            logs = [p for p in (self.out_dir / SUMO_LOG_FILE, self.out_dir / SUMO_ERROR_LOG_FILE) if _nonempty(p)]
            raise RunFailure(f"SUMO refused to start: {exc}" + (f" (see {logs[0]})" if logs else "")) from None
        except Exception:
            self._restore_stderr()
            raise
        _OPEN_WORLD.append(self)
        try:
            self.set_meter("G")  # the meter exists in every run; green unless a strategy drives it
        except Exception:
            self._ls.close()
            _OPEN_WORLD.remove(self)
            self._restore_stderr()
            raise
        self.detector_ids = [f"alinea_{i}" for i in range(scenario.network.main_lanes)]
        self._writer = _TrajectoryWriter(self.out_dir / TRAJECTORY_FILE, self) if write_trajectories else None
        self._vars = [
            self._tc.VAR_POSITION, self._tc.VAR_LANEPOSITION, self._tc.VAR_ROAD_ID, self._tc.VAR_LANE_INDEX,
            self._tc.VAR_SPEED, self._tc.VAR_ACCELERATION, self._tc.VAR_ANGLE, self._tc.VAR_LEADER,
            self._tc.VAR_FUELCONSUMPTION,
        ]
        self.frame: Frame = self._empty_frame()

    # ------------------------------------------------------------------ set-up helpers
    def _redirect_stderr(self) -> None:
        """SUMO prints its warnings (emergency braking, ...) on fd 2 even with --log: send
        fd 2 to sumo-warnings.log while the World lives; Python's sys.stderr keeps the
        terminal through a duplicate of the original fd."""
        self._saved_fd2 = None
        try:
            sys.stderr.flush()
        except Exception:
            pass
        self._saved_fd2 = os.dup(2)
        self._err_file = open(self.out_dir / SUMO_ERROR_LOG_FILE, "ab")
        os.dup2(self._err_file.fileno(), 2)
        self._saved_sys_stderr = sys.stderr
        try:
            real = sys.stderr.fileno() == 2
        except (AttributeError, OSError, ValueError):
            real = False
        if real:
            sys.stderr = io.TextIOWrapper(os.fdopen(os.dup(self._saved_fd2), "wb", buffering=0),
                                          encoding=getattr(sys.stderr, "encoding", "utf-8") or "utf-8",
                                          errors="backslashreplace", line_buffering=True, write_through=True)

    def _restore_stderr(self) -> None:
        if getattr(self, "_saved_fd2", None) is None:
            return
        try:
            if sys.stderr is not self._saved_sys_stderr:
                try:
                    sys.stderr.flush()
                    sys.stderr.close()
                except Exception:
                    pass
                sys.stderr = self._saved_sys_stderr
        finally:
            os.dup2(self._saved_fd2, 2)
            os.close(self._saved_fd2)
            self._saved_fd2 = None
            self._err_file.close()

    def _write_detectors(self, path: Path) -> Path:
        """Induction loops (SUMO E1) across the mainline at s = alinea.detector_s."""
        n = self.network
        s = self.scenario.alinea.detector_s
        if s < n.s_accel_end:
            edge, pos, lanes = E_MAIN_ACC, s, range(1, n.params.main_lanes + 1)
        else:
            edge, pos = E_MAIN_DOWN, s - n.offsets[E_MAIN_DOWN]
            lanes = range(n.params.main_lanes)
        pos = min(max(pos, 0.1), n.lengths[edge] - 0.1)
        lines = ["<additional>\n"]
        for i, ln in enumerate(lanes):
            lines.append(
                f'    <inductionLoop id="alinea_{i}" lane="{edge}_{ln}" pos="{pos:.3f}" period="60" file="{os.devnull}"/>\n'
            )
        lines.append("</additional>\n")
        path.write_text("".join(lines))
        return path

    def _empty_frame(self) -> Frame:
        z = np.zeros(0)
        return Frame(self.step_index, self.t, [], np.zeros(0, np.int64), np.zeros(0, np.int8), z, z, z,
                     np.zeros(0, np.int16), np.zeros(0, np.int8), z, z, z, np.zeros(0, np.int64), z, z, z)

    # ------------------------------------------------------------------ stepping
    def step(self) -> StepEvents:
        """Advance SUMO by one step; read all vehicles; log the truth row group."""
        ls, tc = self._ls, self._tc
        try:
            ls.simulationStep()
        except (ls.TraCIException, ls.FatalTraCIError) as exc:  # SUMO gives up on the scenario mid-run
            raise RunFailure(f"SUMO stopped at t = {self.t:g} s: {exc} (see {self.out_dir / SUMO_LOG_FILE})") from None
        self.step_index += 1
        self.t = self.step_index * self.dt
        departed = list(ls.simulation.getDepartedIDList())
        for vid in departed:
            ls.vehicle.subscribe(vid, self._vars, parameters={tc.VAR_LEADER: LEADER_LOOKAHEAD_M})
        arrived = list(ls.simulation.getArrivedIDList())
        for vid in arrived:
            self._mode_exact.discard(vid)
            self._mode_soft.discard(vid)
            self._held.discard(vid)
            self._merging.discard(vid)
        pairs = [(c.collider, c.victim) for c in ls.simulation.getCollisions()]
        collisions = sorted({v for p in pairs for v in p})
        teleports = list(ls.simulation.getStartingTeleportIDList())
        self.frame = self._read_frame(ls.vehicle.getAllSubscriptionResults())
        self._states = None
        if self._writer is not None:
            self._writer.append(self.frame, self._pending_ann)
        self.frame_annotations = self._pending_ann  # the strategy's columns for this frame
        self._pending_ann = {}
        return StepEvents(departed, arrived, collisions, teleports, pairs)

    def _read_frame(self, res: dict) -> Frame:
        tc = self._tc
        ids = sorted(res)
        rows = [res[v] for v in ids]
        n = len(ids)
        if n == 0:
            return self._empty_frame()
        pos = np.array([r[tc.VAR_POSITION] for r in rows], dtype=float).reshape(n, 2)
        edge = np.fromiter((self._edge_code[r[tc.VAR_ROAD_ID]] for r in rows), np.int16, n)
        lanepos = np.fromiter((r[tc.VAR_LANEPOSITION] for r in rows), float, n)
        speed = np.fromiter((r[tc.VAR_SPEED] for r in rows), float, n)
        lead = [r[tc.VAR_LEADER] for r in rows]
        row_of = {v: i for i, v in enumerate(ids)}
        leader = np.fromiter((row_of.get(lid, -1) if lid else -1 for lid, _ in lead), np.int64, n)
        gap = np.fromiter((d + self.min_gap if lid else -1.0 for lid, d in lead), float, n)
        gap[leader < 0] = -1.0
        lspeed = np.where(leader >= 0, speed[np.maximum(leader, 0)], np.nan)
        idx = np.fromiter((self._index[v] for v in ids), np.int64, n)
        f = Frame(
            step=self.step_index,
            t=self.t,
            ids=ids,
            idx=idx,
            origin=self.demand.origin[idx],
            x=pos[:, 0].copy(),
            y=pos[:, 1].copy(),
            s=self._edge_off[edge] + lanepos,
            edge=edge,
            lane=np.fromiter((r[tc.VAR_LANE_INDEX] for r in rows), np.int8, n),
            speed=speed,
            accel=np.fromiter((r[tc.VAR_ACCELERATION] for r in rows), float, n),
            heading=np.radians(np.fromiter((r[tc.VAR_ANGLE] for r in rows), float, n)),
            leader=leader,
            leader_gap=gap,
            leader_speed=lspeed,
            fuel_sumo_mg_s=np.fromiter((r[tc.VAR_FUELCONSUMPTION] for r in rows), float, n),
        )
        f.__dict__["_rows"] = row_of
        return f

    def vehicle_ids(self) -> list[str]:
        """Ids of the vehicles in the network now, sorted."""
        return list(self.frame.ids)

    def states(self) -> dict[str, VehicleState]:
        """VehicleState of every vehicle now (built once per step, then cached)."""
        if self._states is None:
            f = self.frame
            names = self.edge_names
            out = {}
            for i, vid in enumerate(f.ids):
                li = int(f.leader[i])
                out[vid] = VehicleState(
                    vid=vid,
                    origin=ORIGIN_NAMES[int(f.origin[i])],
                    x=float(f.x[i]),
                    y=float(f.y[i]),
                    s=float(f.s[i]),
                    edge=names[int(f.edge[i])],
                    lane=int(f.lane[i]),
                    speed=float(f.speed[i]),
                    accel=float(f.accel[i]),
                    heading=float(f.heading[i]),
                    length=self.length,
                    width=self.width,
                    leader_id=f.ids[li] if li >= 0 else None,
                    leader_gap=float(f.leader_gap[i]),
                    leader_speed=float(f.leader_speed[i]) if li >= 0 else math.nan,
                )
            self._states = out
        return self._states

    # ------------------------------------------------------------------ actuation
    def set_accel(self, vid: str, accel: float, exact: bool) -> float:
        """Command `accel` (m/s^2) for the coming step; returns the acceleration applied.

        The command is clamped to [-decel, accel] of the vehicle type and the resulting
        speed to [0, v_max]. exact=True: speed mode 0, SUMO follows v + a dt exactly (no
        safety check; collisions are detected and counted). exact=False: SUMO's default
        speed mode, the target speed is capped by SUMO's own safe speed (fallback /
        autonomous agents)."""
        f = self.frame
        v = float(f.speed[f.row(vid)])
        a = min(max(float(accel), -self.decel_max), self.accel_max)
        v_new = min(max(v + a * self.dt, 0.0), self.v_max)
        veh = self._ls.vehicle
        if exact and vid not in self._mode_exact:
            veh.setSpeedMode(vid, SPEED_MODE_EXACT)
            self._mode_exact.add(vid)
            self._mode_soft.discard(vid)
        elif not exact and vid not in self._mode_soft:
            veh.setSpeedMode(vid, SPEED_MODE_DEFAULT)
            self._mode_soft.add(vid)
            self._mode_exact.discard(vid)
        veh.setSpeed(vid, v_new)
        return (v_new - v) / self.dt

    def release(self, vid: str) -> None:
        """Hand `vid` back to SUMO's own car following and lane changing."""
        veh = self._ls.vehicle
        veh.setSpeed(vid, -1.0)
        if vid in self._mode_exact:
            veh.setSpeedMode(vid, SPEED_MODE_DEFAULT)
        self._mode_exact.discard(vid)
        self._mode_soft.discard(vid)
        self._lane_changing(vid, held=False, merging=False)

    def left_neighbours(self, vid: str) -> tuple[str | None, str | None]:
        """Leader and follower of `vid` in the lane to its left (ids; None where there is none)."""
        veh = self._ls.vehicle
        lead, follow = veh.getLeftLeaders(vid), veh.getLeftFollowers(vid)
        return (lead[0][0] if lead else None), (follow[0][0] if follow else None)

    def merge_left(self, vid: str) -> None:
        """Change `vid` one lane to the left within this step, checking only for an immediate
        collision: the caller has checked the gaps (the CAV's merge gate); SUMO's lane changer
        would ask for its driver's secure gaps (tau x v) instead. Undone by `end_merge`."""
        self._lane_changing(vid, merging=True)
        self._ls.vehicle.changeLane(vid, int(self.frame.lane[self.frame.row(vid)]) + 1, self.dt)

    def end_merge(self, vid: str) -> None:
        """Back to SUMO's lane changing (or the held lane) after `merge_left`."""
        if vid in self._merging:  # called for every driven vehicle every step: skip the no-op
            self._lane_changing(vid, merging=False)

    def hold_lane(self, vid: str, hold: bool = True) -> None:
        """Keep `vid` in its lane (only route-forced changes), as the paper assumes for
        selected mainline vehicles; hold=False restores SUMO's default lane changing. A merging
        vehicle (`merge_left`) keeps its merge mode; `end_merge` applies this one."""
        if (vid in self._held) != hold:
            self._lane_changing(vid, held=hold)

    def _lane_changing(self, vid: str, *, held: bool | None = None, merging: bool | None = None) -> None:
        """Set a vehicle's lane-change flags (None: unchanged) and give SUMO the mode they imply:
        merging > held > default. SUMO is told only when the mode changes."""
        before = self._lane_change_mode(vid)
        for flag, group in ((held, self._held), (merging, self._merging)):
            if flag is not None:
                (group.add if flag else group.discard)(vid)
        after = self._lane_change_mode(vid)
        if after != before:
            self._ls.vehicle.setLaneChangeMode(vid, after)

    def _lane_change_mode(self, vid: str) -> int:
        if vid in self._merging:
            return LANE_CHANGE_MODE_MERGE
        return LANE_CHANGE_MODE_HOLD if vid in self._held else LANE_CHANGE_MODE_DEFAULT

    def set_meter(self, state: str) -> None:
        """Ramp meter signal: "G" green, "y" yellow, "r" red (one ramp link)."""
        self._ls.trafficlight.setRedYellowGreenState(METER_TLS, state)
        self.meter_state = state

    def detector_occupancy_pct(self) -> np.ndarray:
        """Occupancy (%) of each ALINEA loop during the last step."""
        il = self._ls.inductionloop
        return np.array([il.getLastStepOccupancy(d) for d in self.detector_ids], dtype=float)

    # ------------------------------------------------------------------ truth log
    def declare_columns(self, **cols: tuple[str, Any] | str) -> None:
        """Declare extra trajectory columns: name=("str"|"float"|"int"|"bool", default) or
        name="float" (default nan / "" / 0 / False). Must happen before the first row group
        is written; `annotate` declares unknown columns on first use until then."""
        for name, spec in cols.items():
            kind, default = (spec, None) if isinstance(spec, str) else spec
            if kind not in _ANNOT_TYPES:
                raise ValueError(f"column {name}: type must be one of {list(_ANNOT_TYPES)}")
            if default is None:
                default = {"str": "", "float": math.nan, "int": 0, "bool": False}[kind]
            if name in self.annotation_columns and self.annotation_columns[name] == (kind, default):
                continue
            if self._schema_frozen:
                raise ValueError(f"trajectory column {name!r} declared after the first row group was written")
            if name in ("step", "t", "vid", "origin", "x", "y", "s", "edge", "lane", "speed", "accel", "leader",
                        "leader_gap"):
                raise ValueError(f"trajectory column {name!r} is a built-in column")
            self.annotation_columns[name] = (kind, default)

    def annotate(self, vid: str, **cols: Any) -> None:
        """Extra per-step values for `vid` (e.g. mode="commanded", cmd_accel=0.4). They go
        into the next row written for it: the row of the step that follows the call."""
        for name, value in cols.items():
            if name not in self.annotation_columns:
                kind = {str: "str", float: "float", int: "int", bool: "bool"}.get(type(value), None)
                if kind is None:
                    raise ValueError(f"column {name}: unsupported value type {type(value).__name__}")
                self.declare_columns(**{name: kind})
        self._pending_ann.setdefault(vid, {}).update(cols)

    # ------------------------------------------------------------------ closing
    def close(self) -> None:
        """Close SUMO (writes tripinfo.xml) and flush trajectories. Idempotent."""
        if self.closed:
            return
        self.closed = True
        try:
            if self._writer is not None:
                self._writer.close()
        finally:
            try:
                self._ls.close()
            finally:
                if self in _OPEN_WORLD:
                    _OPEN_WORLD.remove(self)
                self._restore_stderr()

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def ramp_origin(self) -> int:
        return ORIGIN_RAMP
