"""Write the cross-language test vectors: NAME.msgpack + NAME.json pairs.

The messages are written out by hand below as plain dicts and packed with the reference
`msgpack` library, NOT with the project's codec, so the vectors are an independent statement of
the wire format. Each NAME.json is
  {"description": ..., "valid": true,  "type": "<tag>", "message": {...}}   or
  {"description": ..., "valid": false, "error": {"field": ..., "reason": ...}}
Floats are written with a decimal point and packed as float64; ints as the smallest MessagePack int.

Run: python tests/vectors/generate.py [OUT_DIR]   (default: this directory)
`schema.json` (the JSON Schema of every message, from msgspec) is written next to them as a
reference for implementers.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import msgpack

BSM = {
    "t": "bsm", "v": 1, "msg_cnt": 17, "temp_id": 3735928559, "sec_mark": 12300, "vid": "ramp.3",
    "x": 1204.25, "y": -33.5, "s": -180.75, "edge": "ramp_in", "lane": 0, "origin": "ramp",
    "speed": 14.98, "heading": 72.5, "accel": 0.35, "length": 4.8, "width": 1.8,
    "sim_time": 612.3, "wall_time": 1718000000.125, "seq": 6123,
}
BSM_UNAVAILABLE = {**BSM, "vid": "main.12", "origin": "main", "edge": ":J1_0", "lane": 1, "sec_mark": 65535,
                   "length": 0.0, "width": 0.0, "speed": 0.0, "heading": 0.0, "accel": 0.0, "seq": 0, "msg_cnt": 0}
BSM_LIMITS = {**BSM, "vid": "v", "msg_cnt": 127, "temp_id": 4294967295, "sec_mark": 59999, "lane": 255,
              "x": -10000000.0, "y": 10000000.0, "s": 1000000.0, "speed": 163.8, "heading": 359.9875,
              "accel": -20.0, "length": 40.95, "width": 10.23, "sim_time": 10000000.0, "wall_time": 0.0,
              "seq": 9223372036854775807}
CMD = {"t": "cmd", "v": 1, "vid": "ramp.3", "accel": -1.25, "issued_at": 612.3, "valid_until": 612.5,
       "plan_id": 41, "seq": 88, "mode": "track"}
TICK = {"t": "tick", "v": 1, "step": 6123, "sim_time": 612.3, "phase": "decide",
        "expect": {"main.12": 6123, "ramp.3": 6122, "rsu": 40}}
SENSE = {"t": "sense", "v": 1, "step": 6123, "sim_time": 612.3, "vid": "ramp.3", "x": 1204.25, "y": -33.5,
         "s": -180.75, "edge": "ramp_in", "lane": 0, "origin": "ramp", "speed": 14.98, "accel": 0.35,
         "heading": 72.5, "length": 4.8, "width": 1.8, "leader_gap": 35.5, "leader_speed": 15.2,
         "expect_cmd_seq": 88}
ACK = {"t": "ack", "v": 1, "step": 6123, "phase": "act", "sender": "rsu", "seq": 40, "n": 3}
ACTION = {"t": "action", "v": 1, "step": 6123, "vid": "ramp.3", "accel": -1.25, "mode": "commanded",
          "cmd_seq": 88, "cmd_age_s": 0.1}
SENSES = {"t": "senses", "v": 1, "step": 6123, "sim_time": 612.3, "worker": "w0",
          "senses": [SENSE, {**SENSE, "vid": "main.12", "origin": "main", "edge": "main_in", "lane": 0,
                             "leader_gap": -1.0, "leader_speed": 0.0, "expect_cmd_seq": -1}]}
ACKS = {"t": "acks", "v": 1, "step": 6123, "phase": "sense", "worker": "w0",
        "acks": [{**ACK, "phase": "sense", "sender": "ramp.3", "seq": 6123, "n": 1},
                 {**ACK, "phase": "sense", "sender": "main.12", "seq": 6122, "n": 0}]}
ACTIONS = {"t": "actions", "v": 1, "step": 6123, "worker": "w0",
           "actions": [ACTION, {**ACTION, "vid": "main.12", "mode": "autonomous", "cmd_seq": -1, "cmd_age_s": -1.0}]}
GROUP = {"t": "group", "v": 1, "group_id": 41, "sim_time": 610.0, "leader": "ramp.3",
         "mainline": ["main.12", "main.13"], "ramp": ["ramp.3"], "l_main": 500.0}
PLAN = {"t": "plan", "v": 1, "group_id": 41, "sim_time": 610.0, "order": ["main.12", "ramp.3", "main.13"],
        "fuel_ml": 152.75, "n_candidates": 3,
        "candidates": [{"pattern": "MRM", "fuel_ml": 152.75, "feasible": True},
                       {"pattern": "MMR", "fuel_ml": 160.5, "feasible": True},
                       {"pattern": "RMM", "fuel_ml": 171.0, "feasible": False}],
        "horizon_s": 20.0, "dt": 0.1}

VALID: dict[str, tuple[str, dict[str, Any]]] = {
    "bsm_basic": ("a ramp vehicle's BSM", BSM),
    "bsm_unavailable": ("J2735 'unavailable' codes: sec_mark 65535, size 0; on an internal SUMO edge", BSM_UNAVAILABLE),
    "bsm_limits": ("every BSM field at the end of its range", BSM_LIMITS),
    "cmd_track": ("LQ tracking command", CMD),
    "cmd_hold": ("inflow regulation hold-back", {**CMD, "mode": "hold", "accel": -2.5, "seq": 89}),
    "cmd_release": ("release to autonomous driving", {**CMD, "mode": "release", "accel": 0.0, "valid_until": 612.3}),
    "tick_decide": ("lockstep tick with expected seqs", TICK),
    "tick_sense_empty": ("tick with nothing to wait for", {**TICK, "phase": "sense", "expect": {}}),
    "sense_leader": ("onboard sensing with a leader", SENSE),
    "sense_no_leader": ("onboard sensing, no leader in range", {**SENSE, "leader_gap": -1.0, "leader_speed": 0.0, "expect_cmd_seq": -1}),
    "ack": ("RSU finished the act phase", ACK),
    "action_commanded": ("agent follows command 88", ACTION),
    "action_fallback": ("agent falls back, no command", {**ACTION, "mode": "fallback", "cmd_seq": -1, "cmd_age_s": -1.0, "accel": 0.8}),
    "senses": ("pooled lockstep: the sensing of a worker's two agents in one message", SENSES),
    "senses_empty": ("a sensing batch with no agent", {**SENSES, "senses": []}),
    "acks": ("pooled lockstep: the sense-phase acks of a worker's two agents", ACKS),
    "actions": ("pooled lockstep: the actions of a worker's two agents", ACTIONS),
    "group": ("a merging group: two mainline vehicles, one ramp vehicle", GROUP),
    "plan": ("the chosen merge order with three scored candidates", PLAN),
}

NAN = float("nan")
INVALID: dict[str, tuple[str, Any, str, str]] = {
    # name: (description, payload dict or raw bytes, error field, error reason)
    "bad_bsm_speed_nan": ("speed is NaN", {**BSM, "speed": NAN}, "speed", "nonfinite"),
    "bad_bsm_x_inf": ("x is +inf", {**BSM, "x": math.inf}, "x", "nonfinite"),
    "bad_bsm_speed_high": ("speed above J2735's 163.8 m/s", {**BSM, "speed": 164.0}, "speed", "range"),
    "bad_bsm_msg_cnt": ("msg_cnt 128 (wraps at 127)", {**BSM, "msg_cnt": 128}, "msg_cnt", "range"),
    "bad_bsm_sec_mark": ("sec_mark 60000: neither 0..59999 nor 65535", {**BSM, "sec_mark": 60000}, "sec_mark", "range"),
    "bad_bsm_lane_type": ("lane is a string", {**BSM, "lane": "0"}, "lane", "type"),
    "bad_bsm_vid_wildcard": ("vid contains a key-expression wildcard", {**BSM, "vid": "ramp*"}, "vid", "pattern"),
    "bad_bsm_missing_seq": ("seq missing", {k: v for k, v in BSM.items() if k != "seq"}, "seq", "missing_field"),
    "bad_bsm_unknown_field": ("an extra key", {**BSM, "lat": 33.88}, "lat", "unknown_field"),
    "bad_bsm_oversize": ("a 9 KiB BSM (limit 8 KiB)", {**BSM, "edge": "e" * 9000}, "$", "oversize"),
    "bad_version_2": ("a future schema version", {**BSM, "v": 2}, "v", "version"),
    "bad_unknown_type": ("an unknown type tag", {"t": "spat", "v": 1}, "t", "unknown_type"),
    "bad_cmd_window": ("valid_until before issued_at", {**CMD, "valid_until": 612.0}, "valid_until", "range"),
    "bad_cmd_accel": ("command accel beyond 10 m/s^2", {**CMD, "accel": -12.0}, "accel", "range"),
    "bad_plan_pattern": ("candidate pattern shorter than the order", {**PLAN, "candidates": [{"pattern": "MR", "fuel_ml": 1.0, "feasible": True}]},
                         "candidates[0].pattern", "length"),
    "bad_senses_duplicate": ("the same vehicle twice in a sensing batch", {**SENSES, "senses": [SENSE, SENSE]},
                             "senses", "invalid"),
    "bad_senses_step": ("a Sense of another step inside a batch",
                        {**SENSES, "senses": [{**SENSE, "step": 6122}]}, "senses[0].step", "invalid"),
    "bad_senses_item_nan": ("a NaN speed inside a batch", {**SENSES, "senses": [{**SENSE, "speed": NAN}]},
                            "senses[0].speed", "nonfinite"),
    "bad_acks_phase": ("an act-phase Ack inside a sense-phase batch",
                       {**ACKS, "acks": [{**ACK, "sender": "ramp.3"}]}, "acks[0].phase", "invalid"),
    "bad_actions_item_mode": ("an unknown mode inside an action batch",
                              {**ACTIONS, "actions": [{**ACTION, "mode": "manual"}]}, "actions[0].mode", "enum"),
    "bad_not_a_map": ("an array instead of a map", ["bsm", 1], "$", "type"),
    "bad_truncated": ("a BSM cut in half", msgpack.packb(BSM)[:100], "$", "malformed"),
    "bad_opcode": ("the never-used MessagePack byte 0xc1", b"\xc1", "$", "malformed"),
}


def _pack(obj: Any) -> bytes:
    return obj if isinstance(obj, bytes) else msgpack.packb(obj, use_bin_type=True)


def main(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for name, (desc, msg) in VALID.items():
        (out / f"{name}.msgpack").write_bytes(_pack(msg))
        doc = {"description": desc, "valid": True, "type": msg["t"], "message": msg}
        (out / f"{name}.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    for name, (desc, payload, field, reason) in INVALID.items():
        (out / f"{name}.msgpack").write_bytes(_pack(payload))
        doc = {"description": desc, "valid": False, "error": {"field": field, "reason": reason}}
        (out / f"{name}.json").write_text(json.dumps(doc, indent=2) + "\n")
    try:  # reference schema for implementers (needs the project installed)
        import msgspec

        from messages.schema import Message

        schema = msgspec.json.schema(Message)
        (out / "schema.json").write_text(json.dumps(schema, indent=2, sort_keys=True) + "\n")
    except ImportError:
        pass


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent)
