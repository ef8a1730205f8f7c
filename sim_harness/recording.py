"""Rerun recording of a run: truth, V2X and RSU decisions on two timelines.

Timelines: `step` (sequence, simulation step) and `sim_time` (duration, exactly
round(t * 1e9) ns; the SDK's float path truncates, e.g. 0.3 s -> 299 999 999 ns).

Entity tree (SI units; per-vehicle paths are quantity-first, because viewer queries only
support a `/**` suffix: `/vehicles/speed/**` selects the speed of every vehicle):

    /map/lanes                    static  LineStrips2D, one strip per lane (label = lane id)
    /map/zones/<name>             static  LineStrips2D, zone outlines on the map
    /params                       static  TextDocument, scenario parameters as JSON
    /world/vehicles               every step  Points2D (x, y); class = origin x mode
                                  (colour + legend via the AnnotationContext on /world),
                                  label = vehicle id
    /world/leader                 every step  Points2D under the current ramp leader (the RSU's file: at
                                              its latest BSM position; empty when there is none)
    /timespace/mainline           sampled  Points2D (t, s) of mainline vehicles, colour = speed
    /timespace/ramp               sampled  Points2D (t, s) of the other vehicles
    /timespace/zones              static  Boxes2D [t_first, t_last] x [s0, s1] per zone
    /timespace/plans              per decision  LineStrips2D: predicted (t, s) of the chosen
                                  plan, one strip per group member (label = vehicle id)
    /vehicles/speed/<vid>         sampled  Scalars m/s
    /vehicles/accel/<vid>         sampled  Scalars m/s^2 (actual)
    /vehicles/cmd/<vid>           sampled  Scalars m/s^2 (applied command; [] = none -> gap)
    /vehicles/gap/<vid>           sampled  Scalars m (gap to predecessor; [] = none -> gap)
    /vehicles/mode_counts         every step  Scalars [commanded, fallback, autonomous, sumo]
    /vehicles/mode_changes        on change  TextLog + vid, from, to
    /v2x/{bsm,cmd}/delivered      sampled  one row per step, one instance per delivered
                                  message: vid, seq, sent_t_s, delivered_t_s, latency_ms
    /v2x/cmd_age                  sampled  one instance per vehicle with a command: vid, age_s
    /v2x/stats/{bsm,cmd}_latency_ms  every step with traffic  Scalars [mean, max], all messages
    /v2x/stats/{bsm,cmd}_messages    every step with traffic  Scalars [delivered, lost]
    /v2x/stats/cmd_age_s          every step  Scalars [mean, max]
    /v2x/drops                    every step with losses  TextLog WARN + one instance per
                                  lost message: kind, vid, seq, sent_t_s
    /rsu/decisions                per decision cycle  TextLog + group_id, leader, members,
                                  candidate_orders with candidate_fuel_ml (mL), chosen
    /rsu/predicted_fuel_ml        per decision  Scalars [chosen, worst candidate]
    /rsu/leader                   on change  StateChange + TextLog
    /rsu/inflow/q_suggested_veh_h, /rsu/inflow/q_achieved_veh_h   Scalars veh/h
    /meter/state                  on change  StateChange + TextLog
    /meter/rate_veh_h             Scalars veh/h

"sampled" = every `series_every_steps` (per-vehicle series), `timespace_every_steps`, or
`v2x_every_steps` (per-message records, command ages) steps, on the absolute step number.

Size and cost (measured, rerun-sdk 0.41): a row costs ~18 bytes (row id + two times) and a
chunk ~1.5 kB of schema plus ~30 us of CPU. So per-vehicle entities are sampled, and their
samples are held back and written once per vehicle when it leaves the network, or after
`series_flush_steps` steps at the latest (a few chunks per vehicle instead of one per
flush). Everything else is buffered and written columnar every `flush_every_steps` steps.
An interrupted run therefore keeps everything up to its last flush, except per-vehicle
series younger than `series_flush_steps`; it has no footer: read it with
`RrdReader(path).stream()` or `rerun rrd verify --check-footers false`, repair it with
`rerun rrd optimize FILE -o FIXED.rrd`.

Deterministic content: no `log_time`, no wall-clock recording properties, chunk boundaries
set only by the flush schedule, blueprint ids derived from names. Rerun's chunk/row ids
(TUIDs: wall-clock ns + random) and the blueprint store id still differ between two writes
of the same input, so compare files with `rerun rrd compare A B`, not by bytes.
"""

from __future__ import annotations

import functools
import json
import math
import os
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr
from rerun.chunk import Chunk

from sim_harness.blueprint import send_default_blueprint

# ---------------------------------------------------------------------------------------------
# Display constants

SPEED_COLOR_MAX = 33.0  # m/s: the paper's desired speed (73.8 mph) maps to full green
VEHICLE_RADIUS = 2.0  # m: map marker radius, about half a car length
LEADER_RADIUS = 4.0  # m: marker drawn under the ramp leader
TIMESPACE_POINT_UI = 1.5  # ui points: time-space markers keep their size when zooming
PLAN_LINE_WIDTH_UI = 1.5  # ui points
MAX_CANDIDATES_IN_TEXT = 12  # longer lists stay complete in the structured fields

ORIGINS = ("mainline", "ramp")
MODES = ("commanded", "fallback", "autonomous", "sumo")
V2X_KINDS = ("bsm", "cmd")
_NAN = float("nan")

# Class id = origin index * len(MODES) + mode index. Hue = origin, saturation = control.
_CLASS_COLORS = {
    ("mainline", "commanded"): (31, 119, 180),
    ("mainline", "fallback"): (214, 39, 40),
    ("mainline", "autonomous"): (158, 202, 225),
    ("mainline", "sumo"): (170, 178, 190),
    ("ramp", "commanded"): (255, 127, 14),
    ("ramp", "fallback"): (140, 20, 75),
    ("ramp", "autonomous"): (255, 197, 140),
    ("ramp", "sumo"): (196, 170, 140),
}
_MODE_COLORS = {
    "commanded": (31, 119, 180),
    "fallback": (214, 39, 40),
    "autonomous": (120, 180, 120),
    "sumo": (160, 160, 160),
}
_METER_COLORS = {"green": (40, 180, 60), "red": (220, 40, 40), "off": (150, 150, 150)}
_LANE_COLOR = (110, 110, 110)
_LEADER_COLOR = (250, 40, 200)
_PLAN_COLOR = (250, 40, 200)
_ZONE_COLORS = (("buffer", (255, 160, 0)), ("control", (40, 120, 255)), ("merg", (230, 40, 40)))
_ZONE_DEFAULT_COLOR = (120, 120, 120)
# Red -> yellow -> green (ColorBrewer RdYlGn ends and middle) for slow -> fast.
_SPEED_ANCHORS = np.array([0.0, 0.5, 1.0])
_SPEED_RGB = np.array([[215, 48, 39], [254, 224, 139], [26, 152, 80]], dtype=float)

# 2D views draw +y down; these static transforms put +y (north, and s) up.
_Y_UP = rr.Transform3D(scale=[1.0, -1.0, 1.0])

P_LANES = "/map/lanes"
P_ZONES = "/map/zones"
P_PARAMS = "/params"
P_VEHICLES = "/world/vehicles"
P_LEADER_MARK = "/world/leader"
P_TS_MAIN = "/timespace/mainline"
P_TS_RAMP = "/timespace/ramp"
P_TS_ZONES = "/timespace/zones"
P_TS_PLANS = "/timespace/plans"
P_SPEED = "/vehicles/speed"
P_ACCEL = "/vehicles/accel"
P_CMD = "/vehicles/cmd"
P_GAP = "/vehicles/gap"
P_MODE_COUNTS = "/vehicles/mode_counts"
P_MODE_CHANGES = "/vehicles/mode_changes"
P_DELIVERED = {"bsm": "/v2x/bsm/delivered", "cmd": "/v2x/cmd/delivered"}
P_CMD_AGE = "/v2x/cmd_age"
P_STATS = "/v2x/stats"
P_DROPS = "/v2x/drops"
P_DECISIONS = "/rsu/decisions"
P_FUEL = "/rsu/predicted_fuel_ml"
P_LEADER = "/rsu/leader"
P_Q_SUGGESTED = "/rsu/inflow/q_suggested_veh_h"
P_Q_ACHIEVED = "/rsu/inflow/q_achieved_veh_h"
P_METER = "/meter/state"
P_METER_RATE = "/meter/rate_veh_h"


def class_id(origin: str, mode: str) -> int:
    """Annotation class of a vehicle marker: origin index * 4 + mode index."""
    return ORIGINS.index(origin) * len(MODES) + MODES.index(mode)


def to_ns(t: np.ndarray | float) -> np.ndarray:
    """Seconds -> integer nanoseconds, rounded half to even (not truncated)."""
    return np.rint(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64)


def _ns(t: float) -> int:
    """Scalar `to_ns` without numpy overhead (round() is also half to even)."""
    return round(float(t) * 1e9)


def speed_colors(speed: np.ndarray, v_max: float = SPEED_COLOR_MAX) -> np.ndarray:
    """RGB (n, 3) uint8: red at 0, yellow at v_max/2, green at >= v_max (clipped)."""
    u = np.clip(np.asarray(speed, dtype=np.float64) / v_max, 0.0, 1.0)
    rgb = np.stack([np.interp(u, _SPEED_ANCHORS, _SPEED_RGB[:, c]) for c in range(3)], axis=1)
    return np.rint(rgb).astype(np.uint8)


def rerun_cli() -> list[str]:
    """Command prefix of the Rerun CLI binary bundled with rerun-sdk.

    Resolved like rerun_cli/__main__.py (RERUN_CLI_PATH overrides), but run directly:
    `python -m rerun_cli` drops the exit code in 0.41 (its __main__ never calls sys.exit).
    """
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return [override]
    import rerun_cli as _cli

    base = Path(_cli.__file__).resolve().parent
    if sys.platform == "darwin" and (base / "Rerun.app").exists():
        return [str(base / "Rerun.app" / "Contents" / "MacOS" / "Rerun")]
    return [str(base / ("rerun.exe" if sys.platform.startswith("win") else "rerun"))]


def rerun_cli_env() -> dict[str, str]:
    """Environment for a spawned Rerun CLI/viewer with usage analytics off.

    Rerun 0.41 has no RERUN_* opt-out variable: its analytics pipeline is disabled when `CI`
    is set, unless FORCE_RERUN_ANALYTICS is (re_analytics, native/pipeline.rs). The permanent,
    user-wide opt-out is `rerun analytics disable`.
    """
    env = dict(os.environ)
    env.pop("FORCE_RERUN_ANALYTICS", None)
    env["CI"] = env.get("CI") or "1"
    return env


def _zone_color(name: str) -> tuple[int, int, int]:
    low = name.lower()
    for key, color in _ZONE_COLORS:
        if key in low:
            return color
    return _ZONE_DEFAULT_COLOR


def _static_columns(*archetypes: Any) -> list[Any]:
    """Archetypes as one static row, for `send_columns(path, indexes=[], ...)`.

    Static data goes through send_columns rather than `log` so that chunk order in the file
    does not depend on the SDK's background batcher timing.
    """
    cols = []
    for arch in archetypes:
        for batch in arch.as_component_batches():
            cols.append(batch.partition([len(batch.as_arrow_array())]))
    return cols


def _send_static(rec: rr.RecordingStream, path: str, *archetypes: Any) -> None:
    rec.send_columns(path, indexes=[], columns=_static_columns(*archetypes))


def _time_columns(steps: Any, t_ns: Any) -> list[rr.TimeColumn]:
    return [
        rr.TimeColumn("step", sequence=np.asarray(steps, dtype=np.int64)),
        rr.TimeColumn("sim_time", duration=np.asarray(t_ns, dtype=np.int64).astype("timedelta64[ns]")),
    ]


# ---------------------------------------------------------------------------------------------
# Per-vehicle series go through Arrow directly: rr.send_columns costs ~200 us per entity,
# one record batch holding a vehicle's four quantities ~0.3 ms for all four chunks.


@functools.cache
def _scalar_template() -> tuple[pa.DataType, dict[bytes, bytes]]:
    """Arrow type and Rerun field metadata of Scalars:scalars, taken from the SDK itself."""
    batch = Chunk.from_columns(
        "/template", [rr.TimeColumn("step", sequence=[0])], rr.Scalars.columns(scalars=[0.0])
    ).to_record_batch()
    keep = (b"rerun:kind", b"rerun:archetype", b"rerun:component", b"rerun:component_type")
    for f in batch.schema:
        if (f.metadata or {}).get(b"rerun:kind") == b"data":
            return f.type, {k: v for k, v in f.metadata.items() if k in keep}
    raise RuntimeError("no data column in the Scalars template")  # pragma: no cover


_INDEX_FIELDS = (
    pa.field("step", pa.int64(), metadata={b"rerun:kind": b"index", b"rerun:index_name": b"step"}),
    pa.field("sim_time", pa.duration("ns"), metadata={b"rerun:kind": b"index", b"rerun:index_name": b"sim_time"}),
)


def _scalar_field(entity: str) -> pa.Field:
    dtype, meta = _scalar_template()
    comp = meta[b"rerun:component"].decode()
    return pa.field(f"{entity}:{comp}", dtype, metadata={**meta, b"rerun:entity_path": entity.encode()})


def _scalar_list(values: np.ndarray, valid: np.ndarray, empty: np.ndarray | None = None) -> pa.Array:
    """One Scalars cell per row: valid -> [value], empty -> [] (a line break), else null."""
    dtype, _ = _scalar_template()
    if valid.all():
        return pa.ListArray.from_arrays(
            pa.array(np.arange(values.size + 1, dtype=np.int32)), pa.array(values, type=dtype.value_type), type=dtype
        )
    offsets = np.zeros(values.size + 1, dtype=np.int32)
    np.cumsum(valid, out=offsets[1:])
    null = ~valid if empty is None else ~valid & ~empty
    return pa.ListArray.from_arrays(
        pa.array(offsets), pa.array(values[valid], type=dtype.value_type), type=dtype, mask=pa.array(null)
    )


def _breaks(finite: np.ndarray, before: bool) -> np.ndarray:
    """Samples where a value goes from finite to missing; `before` = finiteness of the sample
    preceding the first one."""
    prev = np.empty_like(finite)
    if finite.size:
        prev[0] = before
        prev[1:] = finite[:-1]
    return ~finite & prev


def _json_default(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return str(obj)


# ---------------------------------------------------------------------------------------------


@dataclass
class _Buffers:
    """Everything logged since the last flush."""

    # every step: (step, t_ns, ids, xy float32 (n, 2), class ids, mode indices)
    frames: list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    # sampled per-vehicle series: (step, t_ns, ids, speed, accel, cmd, gap)
    series: list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = field(
        default_factory=list
    )
    # sampled time-space: (step, t, t_ns, s, speed, mainline_mask)
    timespace: list[tuple[int, float, int, np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    # V2X messages as logged: (kind, step, t, vid, seq, sent_t, delivered_t or NaN, dropped)
    v2x: list[tuple[str, int, float, str, int, float, float, bool]] = field(default_factory=list)
    # command ages: (step, t_ns, ids, age_s)
    cmd_age: list[tuple[int, int, np.ndarray, np.ndarray]] = field(default_factory=list)
    decisions: list[dict[str, Any]] = field(default_factory=list)
    leader_events: list[tuple[int, int, str]] = field(default_factory=list)
    meter_events: list[tuple[int, int, str]] = field(default_factory=list)
    meter_rate: list[tuple[int, int, float]] = field(default_factory=list)
    inflow: list[tuple[int, int, float, float]] = field(default_factory=list)
    leader_marks: list[tuple[int, int, float, float]] = field(default_factory=list)  # (step, t_ns, x, y)


# Per-vehicle quantities: (entity prefix, may be missing). Missing = NaN in log_step.
_SERIES = ((P_SPEED, False), (P_ACCEL, False), (P_CMD, True), (P_GAP, True))


class Recorder:
    """Writes one process's share of a run's Rerun recording to `path`.

    Processes that pass the same `recording_id` write parts of ONE recording (e.g.
    recording.rrd from the harness, rsu.rrd from the RSU); `rerun a.rrd b.rrd` shows them
    merged. With `enabled=False` every method is a no-op and no file is written.
    Thread-safe: V2X callbacks may log from other threads. Calls after `close()` are ignored.
    Input errors (shapes, unknown origin/mode/kind) raise ValueError: they are bugs in the
    caller, not data.
    """

    def __init__(
        self,
        path: Path,
        recording_id: str,
        app_id: str = "ecoramp",
        enabled: bool = True,
        flush_every_steps: int = 100,
        *,
        series_every_steps: int = 10,
        series_flush_steps: int = 600,
        timespace_every_steps: int = 5,
        v2x_every_steps: int = 10,
        blueprint: bool = True,
        speed_color_max: float = SPEED_COLOR_MAX,
    ):
        for name, value in (
            ("flush_every_steps", flush_every_steps),
            ("series_every_steps", series_every_steps),
            ("series_flush_steps", series_flush_steps),
            ("timespace_every_steps", timespace_every_steps),
            ("v2x_every_steps", v2x_every_steps),
        ):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
        if not recording_id:
            raise ValueError("recording_id: expected a non-empty string")
        self.path = Path(path)
        self.recording_id = str(recording_id)
        self.app_id = app_id
        self.enabled = bool(enabled)
        self.flush_every_steps = flush_every_steps
        self.series_every_steps = series_every_steps
        self.series_flush_steps = series_flush_steps
        self.timespace_every_steps = timespace_every_steps
        self.v2x_every_steps = v2x_every_steps
        self.speed_color_max = float(speed_color_max)
        self.n_flushes = 0
        self._lock = threading.RLock()
        self._buf = _Buffers()
        self._closed = not self.enabled
        self._flush_base: int | None = None
        # State carried across flushes.
        self._leader: str | None = None  # as of the last log_leader call
        self._leader_known = False
        self._leader_written: str | None = None  # in effect at the last frame written
        self._leader_written_known = False
        self._meter_state: str | None = None
        self._last_modes: dict[str, int] = {}  # vid -> mode index in the last frame written
        self._pending: dict[str, list[tuple[np.ndarray, ...]]] = {}  # vid -> unwritten samples
        self._pending_first: dict[str, int] = {}  # vid -> step of its oldest unwritten sample
        self._finite_before: dict[str, list[bool]] = {}  # vid -> cmd/gap finite at last written sample
        self._zones_s: dict[str, tuple[float, float]] = {}
        self._t_first: float | None = None
        self._t_last: float | None = None
        self._rec: rr.RecordingStream | None = None
        if not self.enabled:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        rec = rr.RecordingStream(app_id, recording_id=self.recording_id, send_properties=False)
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        rec.save(self.path)
        _send_static(rec, "/__properties", rr.archetypes.RecordingInfo(name=self.recording_id))
        if blueprint:
            send_default_blueprint(rec, app_id)
        self._rec = rec
        self._log_conventions()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- static ----------------------------------------------------------------------------------
    def _log_conventions(self) -> None:
        rec = self._rec
        assert rec is not None
        annotations = rr.AnnotationContext(
            [
                rr.AnnotationInfo(id=class_id(o, m), label=f"{o} / {m}", color=_CLASS_COLORS[(o, m)])
                for o in ORIGINS
                for m in MODES
            ]
        )
        _send_static(rec, "/map", _Y_UP)
        _send_static(rec, "/world", _Y_UP, annotations)
        _send_static(rec, "/timespace", _Y_UP)
        _send_static(rec, P_VEHICLES, rr.Points2D.from_fields(radii=[VEHICLE_RADIUS], show_labels=False))
        _send_static(
            rec,
            P_LEADER_MARK,
            rr.Points2D.from_fields(radii=[LEADER_RADIUS], colors=[_LEADER_COLOR], show_labels=False),
        )
        ts_style = rr.Points2D.from_fields(radii=rr.Radius.ui_points([TIMESPACE_POINT_UI]), show_labels=False)
        _send_static(rec, P_TS_MAIN, ts_style)
        _send_static(rec, P_TS_RAMP, ts_style)
        for path, names, colors in (
            (f"{P_STATS}/bsm_latency_ms", ["BSM mean", "BSM max"], None),
            (f"{P_STATS}/cmd_latency_ms", ["command mean", "command max"], None),
            (f"{P_STATS}/bsm_messages", ["BSMs delivered", "BSMs lost"], None),
            (f"{P_STATS}/cmd_messages", ["commands delivered", "commands lost"], None),
            (f"{P_STATS}/cmd_age_s", ["mean age", "max age"], None),
            (P_MODE_COUNTS, list(MODES), [_MODE_COLORS[m] for m in MODES]),
            (P_FUEL, ["chosen order", "worst candidate"], None),
            (P_Q_SUGGESTED, ["q_suggested"], None),
            (P_Q_ACHIEVED, ["q_achieved"], None),
            (P_METER_RATE, ["meter rate"], None),
        ):
            _send_static(rec, path, rr.SeriesLines(names=names, colors=colors))
        _send_static(
            rec,
            P_METER,
            rr.StateConfiguration(values=list(_METER_COLORS), colors=list(_METER_COLORS.values())),
        )
        rec.flush()

    def log_static(
        self,
        lanes: list[tuple[str, np.ndarray]],
        zones: dict[str, np.ndarray],
        zone_s: dict[str, tuple[float, float]],
        params: dict,
    ) -> None:
        """Road geometry (lane shapes, zone outlines on the map), zone extents [s0, s1] along
        the path coordinate (for the time-space view), and the scenario parameters."""
        if self._closed:
            return
        strips, labels = [], []
        for lane_id, shape in lanes:
            arr = np.asarray(shape, dtype=np.float64)
            if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 2:
                raise ValueError(f"lanes[{lane_id!r}]: expected a (k>=2, 2) xy shape, got {arr.shape}")
            strips.append(arr)
            labels.append(str(lane_id))
        zone_arrays = {}
        for name, poly in zones.items():
            arr = np.asarray(poly, dtype=np.float64)
            if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 2:
                raise ValueError(f"zones[{name!r}]: expected a (k>=2, 2) polyline, got {arr.shape}")
            zone_arrays[str(name)] = arr
        s_extents = {}
        for name, (s0, s1) in zone_s.items():
            s0, s1 = float(s0), float(s1)
            if not (np.isfinite(s0) and np.isfinite(s1) and s1 > s0):
                raise ValueError(f"zone_s[{name!r}]: expected finite s0 < s1, got {(s0, s1)}")
            s_extents[str(name)] = (s0, s1)
        text = json.dumps(params, indent=2, sort_keys=True, default=_json_default)
        with self._lock:
            rec = self._rec
            if rec is None:
                return
            if strips:
                _send_static(
                    rec,
                    P_LANES,
                    rr.LineStrips2D(
                        strips, labels=labels, colors=[_LANE_COLOR], radii=rr.Radius.ui_points([1.0]), show_labels=False
                    ),
                )
            for name in sorted(zone_arrays):
                _send_static(
                    rec,
                    f"{P_ZONES}/{name}",
                    rr.LineStrips2D(
                        [zone_arrays[name]], labels=[name], colors=[_zone_color(name)], radii=rr.Radius.ui_points([2.0])
                    ),
                )
            _send_static(
                rec,
                P_PARAMS,
                rr.TextDocument(f"# Scenario parameters\n\n```json\n{text}\n```\n", media_type=rr.MediaType.MARKDOWN),
            )
            self._zones_s = s_extents
            self._log_timespace_zones()
            rec.flush()

    def _log_timespace_zones(self) -> None:
        """Zone bands [t_first, t_last] x [s0, s1] (static, refreshed on every flush)."""
        if not self._zones_s or self._rec is None:
            return
        t0 = self._t_first if self._t_first is not None else 0.0
        t1 = self._t_last if self._t_last is not None else t0
        width = max(t1 - t0, 1e-3)
        names = sorted(self._zones_s)
        _send_static(
            self._rec,
            P_TS_ZONES,
            rr.Boxes2D(
                mins=[[t0, self._zones_s[n][0]] for n in names],
                sizes=[[width, self._zones_s[n][1] - self._zones_s[n][0]] for n in names],
                labels=names,
                colors=[_zone_color(n) for n in names],
            ),
        )

    # -- per-step truth ---------------------------------------------------------------------------
    def log_step(
        self,
        step: int,
        t: float,
        ids: list[str],
        origin: np.ndarray,
        x: np.ndarray,
        y: np.ndarray,
        s: np.ndarray,
        speed: np.ndarray,
        accel: np.ndarray,
        mode: np.ndarray,
        cmd: np.ndarray,
        gap: np.ndarray,
        mainline_mask: np.ndarray,
    ) -> None:
        """Ground truth of every vehicle at one step.

        x, y: map position (m); s: path coordinate (m); speed (m/s); accel, cmd (m/s^2);
        gap to predecessor (m); NaN cmd/gap = none. origin in ORIGINS, mode in MODES;
        mainline_mask selects the vehicles drawn in /timespace/mainline.
        """
        if self._closed:
            return
        step = int(step)
        t = float(t)
        n = len(ids)
        ids_a = np.asarray(ids, dtype=str).reshape(n)
        cols = {}
        for name, arr in (("x", x), ("y", y), ("s", s), ("speed", speed), ("accel", accel), ("cmd", cmd), ("gap", gap)):
            a = np.asarray(arr, dtype=np.float64)
            if a.shape != (n,):
                raise ValueError(f"log_step {name}: expected shape ({n},), got {a.shape}")
            cols[name] = a
        for name in ("x", "y", "s", "speed", "accel"):
            if not np.all(np.isfinite(cols[name])):
                raise ValueError(f"log_step {name}: expected finite values")
        org = np.asarray(origin)
        md = np.asarray(mode)
        mask = np.asarray(mainline_mask, dtype=bool)
        for name, a in (("origin", org), ("mode", md), ("mainline_mask", mask)):
            if a.shape != (n,):
                raise ValueError(f"log_step {name}: expected shape ({n},), got {a.shape}")
        is_ramp = org == "ramp"
        if not np.all(is_ramp | (org == "mainline")):
            bad = sorted(set(org.tolist()) - set(ORIGINS))
            raise ValueError(f"log_step origin: expected values in {ORIGINS}, got {bad}")
        mode_idx = np.full(n, -1, dtype=np.int8)
        for i, m in enumerate(MODES):
            mode_idx[md == m] = i
        if np.any(mode_idx < 0):
            bad = sorted(set(md.tolist()) - set(MODES))
            raise ValueError(f"log_step mode: expected values in {MODES}, got {bad}")
        if len(set(ids)) != n:
            raise ValueError("log_step ids: expected unique vehicle ids")
        t_ns = _ns(t)
        xy = np.stack([cols["x"], cols["y"]], axis=1).astype(np.float32)
        cls = is_ramp.astype(np.uint16) * len(MODES) + mode_idx.astype(np.uint16)
        with self._lock:
            if self._closed:
                return
            self._maybe_flush(step)
            b = self._buf
            self._t_first = t if self._t_first is None else min(self._t_first, t)
            self._t_last = t if self._t_last is None else max(self._t_last, t)
            b.frames.append((step, t_ns, ids_a, xy, cls, mode_idx))
            if step % self.series_every_steps == 0:
                b.series.append((step, t_ns, ids_a, cols["speed"], cols["accel"], cols["cmd"], cols["gap"]))
            if step % self.timespace_every_steps == 0:
                b.timespace.append((step, t, t_ns, cols["s"], cols["speed"], mask))

    # -- events ----------------------------------------------------------------------------------
    def log_meter(self, step: int, t: float, state: str, rate_veh_h: float | None) -> None:
        """Ramp meter signal state (written on change) and metering rate (veh/h; None = none)."""
        if self._closed:
            return
        with self._lock:
            if self._closed:
                return
            self._maybe_flush(int(step))
            if state != self._meter_state:
                self._buf.meter_events.append((int(step), _ns(t), str(state)))
                self._meter_state = str(state)
            if rate_veh_h is not None:
                self._buf.meter_rate.append((int(step), _ns(t), float(rate_veh_h)))

    def log_v2x(
        self,
        step: int,
        t: float,
        kind: str,
        vid: str,
        seq: int,
        sent_t: float,
        delivered_t: float | None,
        dropped: bool,
    ) -> None:
        """One BSM or command, logged at (step, t) when its fate is known: delivered at
        delivered_t (latency = delivered_t - sent_t), or declared lost (dropped=True)."""
        if self._closed:
            return
        if kind not in V2X_KINDS:
            raise ValueError(f"log_v2x kind: expected one of {V2X_KINDS}, got {kind!r}")
        if dropped:
            delivered_t = _NAN
        elif delivered_t is None:
            raise ValueError("log_v2x delivered_t: expected a time for a delivered message")
        # hot path (one call per message): convert in bulk at flush time
        self._append(step, "v2x", (kind, step, t, vid, seq, sent_t, delivered_t, dropped))

    def log_cmd_age(self, step: int, t: float, ids: list[str], age_s: np.ndarray) -> None:
        """Age (s) of each vehicle's last received command; NaN = none received yet."""
        if self._closed:
            return
        ids_a = np.asarray(ids, dtype=str).reshape(len(ids))
        age = np.asarray(age_s, dtype=np.float64)
        if age.shape != ids_a.shape:
            raise ValueError(f"log_cmd_age age_s: expected shape {ids_a.shape}, got {age.shape}")
        self._append(step, "cmd_age", (int(step), _ns(t), ids_a, age))

    def log_decision(
        self,
        step: int,
        t: float,
        group_id: int,
        leader: str,
        members: list[str],
        candidates: list[tuple[list[str], float]],
        chosen: list[str],
        pred_t: np.ndarray,
        pred_s: dict[str, np.ndarray],
    ) -> None:
        """One RSU decision cycle: the group, every candidate merge order with its predicted
        fuel (mL), the chosen order, and the chosen plan's predicted path coordinate
        pred_s[vid] (m) at absolute times pred_t (s)."""
        if self._closed:
            return
        pt = np.asarray(pred_t, dtype=np.float64).ravel()
        plans = {}
        for vid, sv in pred_s.items():
            arr = np.asarray(sv, dtype=np.float64).ravel()
            if arr.shape != pt.shape:
                raise ValueError(f"log_decision pred_s[{vid!r}]: expected shape {pt.shape}, got {arr.shape}")
            plans[str(vid)] = arr
        record = {
            "step": int(step),
            "t_ns": _ns(t),
            "group_id": int(group_id),
            "leader": str(leader),
            "members": [str(m) for m in members],
            "candidates": [([str(v) for v in order], float(fuel)) for order, fuel in candidates],
            "chosen": [str(c) for c in chosen],
            "pred_t": pt,
            "pred_s": plans,
        }
        self._append(record["step"], "decisions", record)

    def log_leader(self, step: int, t: float, leader: str | None) -> None:
        """Current ramp leader (written on change); None = no leader."""
        if self._closed:
            return
        with self._lock:
            if self._closed:
                return
            self._maybe_flush(int(step))
            new = None if leader is None else str(leader)
            if not self._leader_known or new != self._leader:
                self._buf.leader_events.append((int(step), _ns(t), "" if new is None else new))
            self._leader = new
            self._leader_known = True

    def log_leader_mark(self, step: int, t: float, x: float | None, y: float | None) -> None:
        """The ramp leader's position as this process knows it (the RSU: from its latest BSM), for a
        recording without vehicle frames; one with frames draws `/world/leader` from them.
        x = y = None: no leader (the marker is cleared)."""
        xy = (math.nan, math.nan) if x is None or y is None else (float(x), float(y))
        self._append(step, "leader_marks", (int(step), _ns(t), *xy))

    def log_inflow(self, step: int, t: float, q_suggested_veh_h: float, q_achieved_veh_h: float) -> None:
        """Inflow regulation: the RSU's suggested ramp inflow versus the achieved one (veh/h)."""
        self._append(step, "inflow", (int(step), _ns(t), float(q_suggested_veh_h), float(q_achieved_veh_h)))

    # -- flushing ----------------------------------------------------------------------------------
    def _append(self, step: int, rows: str, row: object) -> None:
        """Buffer one row in `_Buffers.<rows>` at `step` (flushing first when a batch is due); a no-op
        once closed."""
        with self._lock:
            if self._closed:
                return
            self._maybe_flush(int(step))
            getattr(self._buf, rows).append(row)

    def _maybe_flush(self, step: int) -> None:
        if self._flush_base is None:
            self._flush_base = step
        elif step >= self._flush_base + self.flush_every_steps:
            self._flush_locked(all_series=False)
            self._flush_base = step

    def flush(self) -> None:
        """Write everything buffered so far, per-vehicle series included, to the file."""
        with self._lock:
            if not self._closed:
                self._flush_locked(all_series=True)

    def close(self) -> None:
        """Write everything, finalize the file (footer). Idempotent; safe in `finally`."""
        with self._lock:
            if self._closed:
                return
            try:
                self._flush_locked(all_series=True)
            finally:
                self._closed = True
                rec, self._rec = self._rec, None
                if rec is not None:
                    rec.flush()
                    rec.disconnect()

    def _flush_locked(self, all_series: bool) -> None:
        rec = self._rec
        if rec is None:
            return
        b, self._buf = self._buf, _Buffers()
        self._emit_frames(rec, b)
        self._emit_modes(rec, b)
        self._emit_series(rec, b, all_series)
        self._emit_timespace(rec, b)
        self._emit_v2x(rec, b)
        self._emit_cmd_age(rec, b)
        self._emit_decisions(rec, b)
        self._emit_states(rec, b)
        self._emit_scalars(rec, b)
        self._log_timespace_zones()
        rec.flush()
        self.n_flushes += 1

    def _emit_frames(self, rec: rr.RecordingStream, b: _Buffers) -> None:
        if b.frames:
            fr = sorted(b.frames, key=lambda f: f[0])
            idx = _time_columns([f[0] for f in fr], [f[1] for f in fr])
            rec.send_columns(
                P_VEHICLES,
                indexes=idx,
                columns=rr.Points2D.columns(
                    positions=np.concatenate([f[3] for f in fr]).reshape(-1, 2),
                    class_ids=np.concatenate([f[4] for f in fr]),
                    labels=np.concatenate([f[2] for f in fr]).tolist(),
                ).partition([len(f[2]) for f in fr]),
            )
            counts = np.stack([np.bincount(f[5], minlength=len(MODES)) for f in fr]).astype(np.float64)
            rec.send_columns(
                P_MODE_COUNTS,
                indexes=idx,
                columns=rr.Scalars.columns(scalars=counts.ravel()).partition(np.full(len(fr), len(MODES))),
            )
        self._emit_leader_mark(rec, b)

    def _emit_leader_mark(self, rec: rr.RecordingStream, b: _Buffers) -> None:
        """Marker on the ramp leader in effect at each frame (last log_leader at or before it)."""
        if not b.frames:
            return
        events = sorted(b.leader_events, key=lambda e: e[0])
        known, who = self._leader_written_known, self._leader_written
        steps, t_ns, xy = [], [], []
        i = 0
        for f in sorted(b.frames, key=lambda f: f[0]):
            while i < len(events) and events[i][0] <= f[0]:
                known, who = True, events[i][2] or None
                i += 1
            if not known:
                continue
            hit = np.flatnonzero(f[2] == who) if who is not None else np.empty(0, dtype=int)
            steps.append(f[0])
            t_ns.append(f[1])
            xy.append(f[3][hit])
        self._leader_written_known, self._leader_written = known, who
        if steps:
            rec.send_columns(
                P_LEADER_MARK,
                indexes=_time_columns(steps, t_ns),
                columns=rr.Points2D.columns(positions=np.concatenate(xy).reshape(-1, 2)).partition([len(p) for p in xy]),
            )

    def _emit_modes(self, rec: rr.RecordingStream, b: _Buffers) -> None:
        """Mode changes of vehicles present in two consecutive frames (this flush and the last)."""
        if not b.frames:
            return
        fr = sorted(b.frames, key=lambda f: f[0])
        pos = np.concatenate([np.full(len(f[2]), k, dtype=np.int64) for k, f in enumerate(fr)])
        ids = np.concatenate([f[2] for f in fr])
        modes = np.concatenate([f[5] for f in fr]).astype(np.int64)
        last = self._last_modes
        self._last_modes = dict(zip(fr[-1][2].tolist(), fr[-1][5].tolist(), strict=True))  # latest frame
        if ids.size == 0:
            return
        o = np.lexsort((pos, ids))
        ids, pos, modes = ids[o], pos[o], modes[o]
        prev = np.full(ids.size, -1, dtype=np.int64)
        cont = np.zeros(ids.size, dtype=bool)
        cont[1:] = (ids[1:] == ids[:-1]) & (pos[1:] == pos[:-1] + 1)
        prev[1:][cont[1:]] = modes[:-1][cont[1:]]
        for k in np.flatnonzero(~cont & (pos == 0)).tolist():
            prev[k] = last.get(str(ids[k]), -1)
        ch = np.flatnonzero((prev >= 0) & (modes != prev))
        if ch.size == 0:
            return
        ch = ch[np.lexsort((ids[ch], pos[ch]))]
        frm = [MODES[m] for m in prev[ch].tolist()]
        to = [MODES[m] for m in modes[ch].tolist()]
        vid = ids[ch].tolist()
        rec.send_columns(
            P_MODE_CHANGES,
            indexes=_time_columns([fr[p][0] for p in pos[ch].tolist()], [fr[p][1] for p in pos[ch].tolist()]),
            columns=[
                *rr.TextLog.columns(
                    text=[f"{v}: {a} -> {z}" for v, a, z in zip(vid, frm, to, strict=True)],
                    level=["WARN" if z == "fallback" else "INFO" for z in to],
                ),
                *rr.AnyValues.columns(vid=vid, **{"from": frm}, to=to),
            ],
        )

    def _emit_series(self, rec: rr.RecordingStream, b: _Buffers, write_all: bool) -> None:
        """Queue this flush's samples per vehicle; write vehicles that left, that have waited
        `series_flush_steps`, or all of them (`write_all`)."""
        if b.series:
            steps = np.concatenate([np.full(len(e[2]), e[0], dtype=np.int64) for e in b.series])
            ns = np.concatenate([np.full(len(e[2]), e[1], dtype=np.int64) for e in b.series])
            ids = np.concatenate([e[2] for e in b.series])
            vals = [np.concatenate([e[3 + q] for e in b.series]) for q in range(len(_SERIES))]
            if ids.size:
                o = np.lexsort((steps, ids))
                ids, steps, ns = ids[o], steps[o], ns[o]
                vals = [v[o] for v in vals]
                cut = np.flatnonzero(ids[1:] != ids[:-1]) + 1
                for a, z in zip(np.r_[0, cut].tolist(), np.r_[cut, ids.size].tolist(), strict=True):
                    vid = str(ids[a])
                    self._pending.setdefault(vid, []).append((steps[a:z], ns[a:z], *(v[a:z] for v in vals)))
                    self._pending_first.setdefault(vid, int(steps[a]))
        if not self._pending:
            return
        latest = max(b.frames, key=lambda f: f[0]) if b.frames else None
        present = set(latest[2].tolist()) if latest is not None else set()
        newest = latest[0] if latest is not None else None
        due = []
        for vid in sorted(self._pending):
            if write_all or vid not in present:
                due.append(vid)
            elif newest is not None and newest + 1 - self._pending_first[vid] >= self.series_flush_steps:
                due.append(vid)
        chunks: list[Chunk] = []
        for vid in due:
            segs = self._pending.pop(vid)
            self._pending_first.pop(vid)
            st = np.concatenate([s[0] for s in segs])
            fields = list(_INDEX_FIELDS)
            arrays = [pa.array(st), pa.array(np.concatenate([s[1] for s in segs]), type=pa.duration("ns"))]
            before = self._finite_before.get(vid, [False, False])
            after = list(before)
            for q, (prefix, optional) in enumerate(_SERIES):
                v = np.concatenate([s[2 + q] for s in segs])
                finite = np.isfinite(v)
                empty = None
                if optional:
                    k = 0 if prefix == P_CMD else 1
                    empty = _breaks(finite, before[k])
                    after[k] = bool(finite[-1]) if finite.size else before[k]
                    if not finite.any() and not empty.any():
                        continue
                fields.append(_scalar_field(f"{prefix}/{vid}"))
                arrays.append(_scalar_list(v, finite, empty))
            if vid in present:
                self._finite_before[vid] = after
            else:
                self._finite_before.pop(vid, None)
            chunks.extend(Chunk.from_record_batch(pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields))))
        if chunks:
            rec.send_chunks(chunks)

    def _emit_timespace(self, rec: rr.RecordingStream, b: _Buffers) -> None:
        if not b.timespace:
            return
        ts = sorted(b.timespace, key=lambda e: e[0])
        t_all = np.concatenate([np.full(len(e[3]), e[1]) for e in ts])
        s_all = np.concatenate([e[3] for e in ts])
        rgb_all = speed_colors(np.concatenate([e[4] for e in ts]), self.speed_color_max)
        main_all = np.concatenate([e[5] for e in ts])
        row = np.concatenate([np.full(len(e[3]), i) for i, e in enumerate(ts)])
        idx = _time_columns([e[0] for e in ts], [e[2] for e in ts])
        for path, sel in ((P_TS_MAIN, main_all), (P_TS_RAMP, ~main_all)):
            if not sel.any():
                continue
            rec.send_columns(
                path,
                indexes=idx,
                columns=rr.Points2D.columns(
                    positions=np.stack([t_all[sel], s_all[sel]], axis=1).astype(np.float32),
                    colors=rgb_all[sel],
                ).partition(np.bincount(row[sel], minlength=len(ts))),
            )

    def _emit_v2x(self, rec: rr.RecordingStream, b: _Buffers) -> None:
        if not b.v2x:
            return
        k_, st_, t_, v_, q_, s_, d_, x_ = zip(*b.v2x, strict=True)
        steps = np.asarray(st_, dtype=np.int64)
        o = np.argsort(steps, kind="stable")
        steps = steps[o]
        kinds = np.asarray(k_)[o]
        t_ns = to_ns(np.asarray(t_, dtype=np.float64))[o]
        vids = np.asarray(v_, dtype=str)[o]
        seqs = np.asarray(q_, dtype=np.int64)[o]
        sent = np.asarray(s_, dtype=np.float64)[o]
        delivered = np.asarray(d_, dtype=np.float64)[o]
        dropped = np.asarray(x_, dtype=bool)[o]
        latency_ms = (delivered - sent) * 1e3
        # the row time of a step is the time logged with its first message
        st_all, first = np.unique(steps, return_index=True)
        ns_of = dict(zip(st_all.tolist(), t_ns[first].tolist(), strict=True))
        for kind in V2X_KINDS:
            k = kinds == kind
            if not k.any():
                continue
            st, inv = np.unique(steps[k], return_inverse=True)
            ok = ~dropped[k]
            lat = latency_ms[k]
            n_ok = np.bincount(inv, weights=ok, minlength=st.size)
            n_lost = np.bincount(inv, weights=~ok, minlength=st.size)
            sum_lat = np.bincount(inv, weights=np.where(ok, lat, 0.0), minlength=st.size)
            max_lat = np.full(st.size, -np.inf)
            np.maximum.at(max_lat, inv[ok], lat[ok])
            st_ns = np.array([ns_of[x] for x in st.tolist()], dtype=np.int64)
            has = n_ok > 0
            if has.any():
                rec.send_columns(
                    f"{P_STATS}/{kind}_latency_ms",
                    indexes=_time_columns(st[has], st_ns[has]),
                    columns=rr.Scalars.columns(
                        scalars=np.stack([sum_lat[has] / n_ok[has], max_lat[has]], axis=1).ravel()
                    ).partition(np.full(int(has.sum()), 2)),
                )
            rec.send_columns(
                f"{P_STATS}/{kind}_messages",
                indexes=_time_columns(st, st_ns),
                columns=rr.Scalars.columns(scalars=np.stack([n_ok, n_lost], axis=1).ravel()).partition(
                    np.full(st.size, 2)
                ),
            )
            samp = np.flatnonzero(k & ~dropped & (steps % self.v2x_every_steps == 0))
            if samp.size:
                s_steps, counts = np.unique(steps[samp], return_counts=True)
                rec.send_columns(
                    P_DELIVERED[kind],
                    indexes=_time_columns(s_steps, [ns_of[x] for x in s_steps.tolist()]),
                    columns=rr.AnyValues.columns(
                        vid=vids[samp].tolist(),
                        seq=seqs[samp],
                        sent_t_s=sent[samp],
                        delivered_t_s=delivered[samp],
                        latency_ms=latency_ms[samp],
                    ).partition(counts),
                )
        if dropped.any():
            d = np.flatnonzero(dropped)
            d_steps, counts = np.unique(steps[d], return_counts=True)
            texts = []
            a = 0
            for c in counts.tolist():
                sel = d[a : a + c]
                a += c
                shown = ", ".join(
                    f"{'BSM from' if kinds[i] == 'bsm' else 'command to'} {vids[i]} #{seqs[i]}" for i in sel[:5]
                )
                texts.append(f"{c} lost: {shown}" + (f", ... (+{c - 5} more)" if c > 5 else ""))
            rec.send_columns(
                P_DROPS,
                indexes=_time_columns(d_steps, [ns_of[x] for x in d_steps.tolist()]),
                columns=[
                    *rr.TextLog.columns(text=texts, level=["WARN"] * len(texts)),
                    *rr.AnyValues.columns(
                        kind=kinds[d].tolist(), vid=vids[d].tolist(), seq=seqs[d], sent_t_s=sent[d]
                    ).partition(counts),
                ],
            )

    def _emit_cmd_age(self, rec: rr.RecordingStream, b: _Buffers) -> None:
        if not b.cmd_age:
            return
        entries = sorted(b.cmd_age, key=lambda e: e[0])
        rows_ok, stats = [], []
        for i, (_s, _n, _ids, age) in enumerate(entries):
            fin = age[np.isfinite(age)]
            if fin.size:
                rows_ok.append(i)
                stats.append((fin.mean(), fin.max()))
        if rows_ok:
            rec.send_columns(
                f"{P_STATS}/cmd_age_s",
                indexes=_time_columns([entries[i][0] for i in rows_ok], [entries[i][1] for i in rows_ok]),
                columns=rr.Scalars.columns(scalars=np.asarray(stats).ravel()).partition(np.full(len(rows_ok), 2)),
            )
        # vehicles without a command yet have no age (NaN is not written: NaN != NaN would
        # make `rerun rrd compare` call two identical files different)
        samp = [(e[0], e[1], e[2][np.isfinite(e[3])], e[3][np.isfinite(e[3])]) for e in entries]
        samp = [e for e in samp if e[0] % self.v2x_every_steps == 0]
        if samp:
            rec.send_columns(
                P_CMD_AGE,
                indexes=_time_columns([e[0] for e in samp], [e[1] for e in samp]),
                columns=rr.AnyValues.columns(
                    vid=np.concatenate([e[2] for e in samp]).tolist(),
                    age_s=np.concatenate([e[3] for e in samp]),
                ).partition([len(e[2]) for e in samp]),
            )

    def _emit_decisions(self, rec: rr.RecordingStream, b: _Buffers) -> None:
        if not b.decisions:
            return
        ds = sorted(b.decisions, key=lambda d: d["step"])
        n = len(ds)
        chosen_fuel = np.array([next((f for o, f in d["candidates"] if o == d["chosen"]), np.nan) for d in ds])
        texts = []
        for d, cf in zip(ds, chosen_fuel.tolist(), strict=True):
            cands = d["candidates"]
            shown = ", ".join(f"{'>'.join(o)} {f:.2f} mL" for o, f in cands[:MAX_CANDIDATES_IN_TEXT])
            more = f", ... (+{len(cands) - MAX_CANDIDATES_IN_TEXT} more)" if len(cands) > MAX_CANDIDATES_IN_TEXT else ""
            texts.append(
                f"group {d['group_id']} (leader {d['leader']}, {len(d['members'])} vehicles): chosen "
                f"{'>'.join(d['chosen'])} ({cf:.2f} mL) of {len(cands)} candidates: {shown}{more}"
            )
        cols = [
            *rr.TextLog.columns(text=texts, level=["INFO"] * n),
            *rr.AnyValues.columns(
                group_id=np.array([d["group_id"] for d in ds], dtype=np.int64),
                leader=[d["leader"] for d in ds],
                chosen=[">".join(d["chosen"]) for d in ds],
                chosen_fuel_ml=chosen_fuel,
                n_candidates=np.array([len(d["candidates"]) for d in ds], dtype=np.int64),
            ),
            *rr.AnyValues.columns(members=[m for d in ds for m in d["members"]]).partition(
                [len(d["members"]) for d in ds]
            ),
            *rr.AnyValues.columns(
                candidate_orders=[">".join(o) for d in ds for o, _ in d["candidates"]],
                candidate_fuel_ml=np.array([f for d in ds for _, f in d["candidates"]], dtype=np.float64),
            ).partition([len(d["candidates"]) for d in ds]),
        ]
        idx = _time_columns([d["step"] for d in ds], [d["t_ns"] for d in ds])
        rec.send_columns(P_DECISIONS, indexes=idx, columns=cols)
        with_cands = [i for i, d in enumerate(ds) if d["candidates"]]
        if with_cands:
            worst = [max(f for _, f in ds[i]["candidates"]) for i in with_cands]
            rec.send_columns(
                P_FUEL,
                indexes=_time_columns([ds[i]["step"] for i in with_cands], [ds[i]["t_ns"] for i in with_cands]),
                columns=rr.Scalars.columns(scalars=np.stack([chosen_fuel[with_cands], worst], axis=1).ravel()).partition(
                    np.full(len(with_cands), 2)
                ),
            )
        with_plans = [d for d in ds if d["pred_s"]]
        if with_plans:
            strips, labels, counts = [], [], []
            for d in with_plans:
                for vid in sorted(d["pred_s"]):
                    strips.append(np.stack([d["pred_t"], d["pred_s"][vid]], axis=1).astype(np.float32))
                    labels.append(vid)
                counts.append(len(d["pred_s"]))
            rec.send_columns(
                P_TS_PLANS,
                indexes=_time_columns([d["step"] for d in with_plans], [d["t_ns"] for d in with_plans]),
                columns=rr.LineStrips2D.columns(
                    strips=strips,
                    colors=[_PLAN_COLOR] * len(strips),
                    radii=rr.Radius.ui_points([PLAN_LINE_WIDTH_UI / 2] * len(strips)),
                    labels=labels,
                ).partition(counts),
            )

    def _emit_states(self, rec: rr.RecordingStream, b: _Buffers) -> None:
        for path, events, what in ((P_LEADER, b.leader_events, "ramp leader"), (P_METER, b.meter_events, "meter")):
            if not events:
                continue
            ev = sorted(events, key=lambda e: e[0])
            rec.send_columns(
                path,
                indexes=_time_columns([e[0] for e in ev], [e[1] for e in ev]),
                columns=[
                    *rr.StateChange.columns(state=[e[2] for e in ev]),
                    *rr.TextLog.columns(text=[f"{what}: {e[2] or 'none'}" for e in ev], level=["INFO"] * len(ev)),
                ],
            )

    def _emit_scalars(self, rec: rr.RecordingStream, b: _Buffers) -> None:
        if b.meter_rate:
            ev = sorted(b.meter_rate, key=lambda e: e[0])
            rec.send_columns(
                P_METER_RATE,
                indexes=_time_columns([e[0] for e in ev], [e[1] for e in ev]),
                columns=rr.Scalars.columns(scalars=np.array([e[2] for e in ev])),
            )
        if b.leader_marks:
            ev = sorted(b.leader_marks, key=lambda e: e[0])
            xy = np.array([e[2:] for e in ev]).reshape(-1, 2)
            some = ~np.isnan(xy[:, 0])  # (an empty row: no leader)
            rec.send_columns(P_LEADER_MARK, indexes=_time_columns([e[0] for e in ev], [e[1] for e in ev]),
                             columns=rr.Points2D.columns(positions=xy[some]).partition(some.astype(int).tolist()))
        if b.inflow:
            ev = sorted(b.inflow, key=lambda e: e[0])
            idx = _time_columns([e[0] for e in ev], [e[1] for e in ev])
            rec.send_columns(P_Q_SUGGESTED, indexes=idx, columns=rr.Scalars.columns(scalars=np.array([e[2] for e in ev])))
            rec.send_columns(P_Q_ACHIEVED, indexes=idx, columns=rr.Scalars.columns(scalars=np.array([e[3] for e in ev])))
