"""Garbage on the wire is rejected and counted, never a crash (issue 5, Robustness).

Real processes and a real router: a Zenoh router in the test, the real RSU process and the real
agent process, and a full `ecoramp run` flooded by a separate process. Every payload is built with
the `msgpack` reference library (never the project's codec), and each comes with the rejection
reason the wire contract (`messages.errors.CodecError`, `messages.transport`) says it must get; for
seeded random bytes the reason is predicted by the reference library (an exception -> `malformed`,
a non-map value -> `type`). Each process's own counters are then compared with those predictions.

Run as a script (`python tests/test_wire_robustness.py --flood ENDPOINT RESULT N`) it is the flooder.
"""

from __future__ import annotations

import json
import math
import os
import random
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import msgpack
import pytest

SITE = "sr91"  # the harness's site (messages.keys.DEFAULT_SITE)
ROOT = f"ecoramp/{SITE}"
REPO = Path(__file__).resolve().parent.parent
PROC_TIMEOUT_S = 60.0  # s (wall) for a process to come up or answer
RANDOM_PAYLOADS = 12  # seeded random payloads per key kind
RANDOM_LEN = 64  # bytes
OVERSIZE_BYTES = 600 * 1024  # above every payload limit (the largest, SenseBatch's, is 512 KiB)
OVER_LIMIT_BYTES = 9 * 1024  # above the 8 KiB limit of BSM, AccelCommand and Sense
NEVER_USED = b"\xc1"  # the one byte the MessagePack spec never assigns: always malformed


# ---------------------------------------------------------------------------------------------
# Messages as plain maps (the wire form), built without the project's codec
# ---------------------------------------------------------------------------------------------
def bsm_map(vid: str, seq: int, t: float = 0.0, **over) -> dict:
    d = {"t": "bsm", "v": 1, "msg_cnt": seq % 128, "temp_id": 12345, "sec_mark": int(round(t * 1000)) % 60000,
         "vid": vid, "x": 100.0, "y": 0.0, "s": -1200.0 - 40.0 * seq, "edge": "main_in", "lane": 0,
         "origin": "main", "speed": 30.0, "heading": 90.0, "accel": 0.0, "length": 5.0, "width": 1.8,
         "sim_time": t, "wall_time": 1.7e9, "seq": seq}
    d.update(over)
    return d


def cmd_map(vid: str, seq: int, accel: float = -1.0, t: float = 0.0, **over) -> dict:
    d = {"t": "cmd", "v": 1, "vid": vid, "accel": accel, "issued_at": t, "valid_until": t + 0.3, "plan_id": 1,
         "seq": seq, "mode": "track"}
    d.update(over)
    return d


def tick_map(step: int, t: float, phase: str, expect: dict[str, int], **over) -> dict:
    d = {"t": "tick", "v": 1, "step": step, "sim_time": t, "phase": phase, "expect": expect}
    d.update(over)
    return d


def sense_map(vid: str, step: int, t: float, **over) -> dict:
    d = {"t": "sense", "v": 1, "step": step, "sim_time": t, "vid": vid, "x": 100.0, "y": 0.0, "s": -1200.0,
         "edge": "main_in", "lane": 0, "origin": "main", "speed": 30.0, "accel": 0.0, "heading": 90.0,
         "length": 5.0, "width": 1.8, "leader_gap": -1.0, "leader_speed": 0.0, "expect_cmd_seq": -1}
    d.update(over)
    return d


def pack(d: object) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def _without(d: dict, key: str) -> dict:
    return {k: v for k, v in d.items() if k != key}


def reference_reason(data: bytes) -> str | None:
    """What the reference library says about a random payload: undecodable -> malformed,
    a value that is not a map -> type; None when it is a map (no prediction)."""
    try:
        value = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception:  # noqa: BLE001 -- any failure of the reference decoder means malformed
        return "malformed"
    return None if isinstance(value, dict) else "type"


def random_payloads(rng: random.Random, n: int = RANDOM_PAYLOADS) -> list[tuple[bytes, str]]:
    out = []
    while len(out) < n:
        data = NEVER_USED + rng.randbytes(RANDOM_LEN - 1) if len(out) % 2 else rng.randbytes(RANDOM_LEN)
        reason = reference_reason(data)
        if reason is not None:
            out.append((data, reason))
    return out


def bsm_garbage(vid: str, other: str, rng: random.Random) -> list[tuple[bytes, str]]:
    """Garbage for `ecoramp/<site>/v2x/bsm/<vid>`, each with the reason the RSU must count."""
    good = bsm_map(vid, 0)
    items = [
        (b"", "malformed"),
        (pack(good)[:-7], "malformed"),  # truncated
        (pack(good)[:20], "malformed"),
        (pack(cmd_map(vid, 0)), "unexpected_type"),  # a valid message of the wrong type
        (pack(tick_map(0, 0.0, "decide", {})), "unexpected_type"),
        (pack(bsm_map(vid, 0, speed=float("nan"))), "nonfinite"),
        (pack(bsm_map(vid, 0, x=float("inf"))), "nonfinite"),
        (pack(bsm_map(other, 0)), "key_mismatch"),  # a BSM whose vid differs from its key
        (rng.randbytes(OVERSIZE_BYTES), "oversize"),
        (pack(bsm_map(vid, 0, edge="e" * OVER_LIMIT_BYTES)), "oversize"),
        (pack({**good, "t": "telemetry"}), "unknown_type"),
        (pack({**good, "v": 2}), "version"),
        (pack(list(good.values())), "type"),  # an array, not a map
        (pack(_without(good, "seq")), "missing_field"),
        (pack({**good, "extra": 1}), "unknown_field"),
        (pack(bsm_map(vid, 0, speed=-5.0)), "range"),
        (pack(bsm_map(vid, 0, lane="0")), "type"),
        (pack(bsm_map(vid, 0, origin="sky")), "enum"),
        (pack(bsm_map(vid, 0, sec_mark=60500)), "range"),  # cross-field: neither 0..59999 nor 65535
    ]
    return items + random_payloads(rng)


def cmd_garbage(vid: str, other: str, rng: random.Random) -> list[tuple[bytes, str]]:
    """Garbage for `ecoramp/<site>/v2x/cmd/<vid>`, each with the reason the agent must count."""
    good = cmd_map(vid, 7)
    items = [
        (pack(good)[:-3], "malformed"),
        (pack(bsm_map(vid, 0)), "unexpected_type"),
        (pack(cmd_map(vid, 7, accel=float("nan"))), "nonfinite"),
        (pack(cmd_map(other, 7, accel=2.0)), "key_mismatch"),  # someone else's command on our key
        (pack(cmd_map(vid, 7, accel=50.0)), "range"),
        (pack(cmd_map(vid, 7, valid_until=-1.0)), "range"),
        (pack(cmd_map(vid, 7, issued_at=1.0, valid_until=0.5)), "range"),  # cross-field: expires before issue
        (pack(cmd_map(vid, 7, mode="obey")), "enum"),
        (rng.randbytes(OVERSIZE_BYTES), "oversize"),
        (pack(cmd_map(vid, 7, pad="p" * OVER_LIMIT_BYTES)), "oversize"),
        (pack({**good, "v": 0}), "version"),
        (pack(_without(good, "mode")), "missing_field"),
    ]
    return items + random_payloads(rng)


def sense_garbage(vid: str, other: str, rng: random.Random) -> list[tuple[bytes, str]]:
    good = sense_map(vid, 0, 0.0)
    items = [
        (pack(good)[:-1], "malformed"),
        (pack(cmd_map(vid, 0)), "unexpected_type"),
        (pack(sense_map(vid, 0, 0.0, speed=float("nan"))), "nonfinite"),
        (pack(sense_map(other, 0, 0.0)), "key_mismatch"),
        (pack(sense_map(vid, 0, 0.0, leader_gap=-0.5)), "range"),  # cross-field: -1 or >= 0
        (pack(sense_map(vid, -1, 0.0)), "range"),
        (pack(_without(good, "expect_cmd_seq")), "missing_field"),
    ]
    return items + random_payloads(rng, 4)


def tick_garbage(phase: str) -> list[tuple[bytes, str]]:
    """Garbage for the `clock/tick/<phase>` key: undecodable ticks, and a valid tick of another phase."""
    other = "act" if phase == "decide" else "decide"
    return [
        (pack(bsm_map("v1", 0)), "unexpected_type"),
        (pack(tick_map(0, float("nan"), phase, {})), "nonfinite"),
        (pack(tick_map(0, 0.0, "think", {})), "enum"),
        (pack(tick_map(0, 0.0, phase, {"v1": -3})), "range"),
        (pack(tick_map(0, 0.0, other, {})), "key_mismatch"),
    ]


# ---------------------------------------------------------------------------------------------
# Plumbing: a router in the test, a client session, processes that are always stopped
# ---------------------------------------------------------------------------------------------
class Wire:
    """A client session of the test's router: raw publishing and decoded (reference library) replies."""

    def __init__(self, session):
        self.s = session
        self._pubs: dict[str, object] = {}
        self.cv = threading.Condition()
        self.got: list[tuple[str, dict]] = []
        self.alive: set[str] = set()
        self._subs = [
            session.declare_subscriber(f"{ROOT}/clock/ack/*", self._on),
            session.declare_subscriber(f"{ROOT}/clock/tick/act", self._on),
            session.declare_subscriber(f"{ROOT}/sim/action/*", self._on),
            session.declare_subscriber(f"{ROOT}/sim/actions/*", self._on),
            session.declare_subscriber(f"{ROOT}/v2x/bsm/*", self._on),
            session.liveliness().declare_subscriber(f"{ROOT}/alive/**", self._on_alive, history=True),
        ]

    def _on(self, sample) -> None:
        try:  # our own garbage comes back to us too (local delivery): keep only what decodes
            msg = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        except Exception:  # noqa: BLE001
            return
        if not isinstance(msg, dict):
            return
        with self.cv:
            self.got.append((str(sample.key_expr), msg))
            self.cv.notify_all()

    def _on_alive(self, sample) -> None:
        import zenoh

        with self.cv:
            key = str(sample.key_expr)
            (self.alive.add if sample.kind == zenoh.SampleKind.PUT else self.alive.discard)(key)
            self.cv.notify_all()

    def wait(self, pred, timeout: float = PROC_TIMEOUT_S) -> bool:
        with self.cv:
            return self.cv.wait_for(pred, timeout)

    def wait_reply(self, key: str, pred=lambda m: True, timeout: float = PROC_TIMEOUT_S) -> dict:
        found: list[dict] = []

        def match() -> bool:
            found[:] = [m for k, m in self.got if k == key and pred(m)]
            return bool(found)

        assert self.wait(match, timeout), f"no reply on {key}"
        return found[-1]

    def publisher(self, key: str):
        import zenoh

        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.s.declare_publisher(
                key, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
            end = time.monotonic() + PROC_TIMEOUT_S
            while not pub.matching_status.matching:  # a put before the subscriber is known is lost
                assert time.monotonic() < end, f"nobody subscribes to {key}"
                time.sleep(0.005)
        return pub

    def put(self, key: str, data: bytes) -> None:
        self.publisher(key).put(data)

    def put_all(self, key: str, items: list[tuple[bytes, str]]) -> Counter:
        for data, _ in items:
            self.put(key, data)
        return Counter(reason for _, reason in items)

    def delete(self, key: str) -> None:
        self.publisher(key).delete()

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        for pub in self._pubs.values():
            pub.undeclare()


@pytest.fixture
def wire():
    from messages.session import Router, open_session

    with Router() as router, open_session("client", [router.endpoint]) as session:
        w = Wire(session)
        w.endpoint = router.endpoint
        try:
            yield w
        finally:
            w.close()


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}


@contextmanager
def _running(args: list[str], log: Path) -> Iterator[subprocess.Popen]:
    """`python -m ARGS` with a stdin lifeline, output to `log`; killed on the way out if still running."""
    with open(log, "wb") as fh:
        p = subprocess.Popen([sys.executable, "-m", *args], stdin=subprocess.PIPE, stdout=fh,
                             stderr=subprocess.STDOUT, env=_env(), cwd=REPO)
    try:
        yield p
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def _finish(p: subprocess.Popen, timeout: float = 20.0) -> int:
    """Close the lifeline (stdin) and wait; kill if it does not stop."""
    try:
        if p.stdin and not p.stdin.closed:
            p.stdin.close()
        return p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()
        raise


def _alive(proc: subprocess.Popen, wire: Wire, key: str, log: Path) -> None:
    ok = wire.wait(lambda: key in wire.alive or proc.poll() is not None)
    assert ok and key in wire.alive, f"process never came alive: {log.read_text()[-2000:]}"


# ---------------------------------------------------------------------------------------------
# The RSU
# ---------------------------------------------------------------------------------------------
@pytest.mark.timeout(180)
def test_rsu_rejects_and_counts_garbage_and_keeps_answering_ticks(wire, tmp_path):
    rng = random.Random(5)
    out = tmp_path / "rsu"
    log = tmp_path / "rsu.log"
    with _running(["rsu.process", "--connect", wire.endpoint, "--out", str(out), "--lifeline"], log) as rsu:
        _alive(rsu, wire, f"{ROOT}/alive/rsu", log)
        # two mainline cars upstream and a ramp car in the ramp buffer zone: (origin, s at t=0 (m), speed (m/s))
        plausible = {"m000001": ("main", -600.0, 30.0), "m000002": ("main", -650.0, 30.0),
                     "r000001": ("ramp", -300.0, 15.0)}
        vids = list(plausible)
        expected: Counter = Counter()
        for step in range(3):
            t = round(0.1 * step, 1)
            # garbage on every vehicle's BSM key and on the clock, then that step's valid BSMs and Tick
            for i, vid in enumerate(vids):
                expected += wire.put_all(f"{ROOT}/v2x/bsm/{vid}", bsm_garbage(vid, vids[i - 1], rng))
                wire.delete(f"{ROOT}/v2x/bsm/{vid}")
                expected["delete"] += 1
            expected += wire.put_all(f"{ROOT}/clock/tick/decide", tick_garbage("decide"))
            for vid, (origin, s0, v) in plausible.items():
                wire.put(f"{ROOT}/v2x/bsm/{vid}", pack(bsm_map(vid, step, t, origin=origin, s=s0 + v * t, speed=v)))
            wire.put(f"{ROOT}/clock/tick/decide", pack(tick_map(step, t, "decide", {v: step for v in vids})))
            reply = wire.wait_reply(f"{ROOT}/clock/tick/act", lambda m, k=step: m.get("step") == k)
            assert reply["t"] == "tick" and reply["phase"] == "act" and reply["sim_time"] == t
            assert rsu.poll() is None
        time.sleep(0.5)  # the last garbage callbacks finish before the lifeline closes
        assert _finish(rsu) == 0, log.read_text()[-2000:]
    stats = json.loads((out / "rsu_stats.json").read_text())
    assert stats["rejected"] == dict(expected)
    assert sum(expected.values()) > 150
    # the valid BSMs all got through: received and delivered, none missing at a Tick
    assert stats["uplink"]["received"] == stats["uplink"]["delivered"] == 3 * len(vids)
    assert stats["missing_bsm"] == 0


# ---------------------------------------------------------------------------------------------
# The agent
# ---------------------------------------------------------------------------------------------
@pytest.mark.timeout(180)
def test_agent_rejects_and_counts_garbage_and_keeps_following_valid_commands(wire, tmp_path):
    rng = random.Random(7)
    vid, other = "m000042", "m000043"
    stats_file = tmp_path / "agent_stats.jsonl"
    log = tmp_path / "agent.log"
    conf = json.dumps({"connect": [wire.endpoint], "stats_file": str(stats_file)})
    cmd_key, sense_key = f"{ROOT}/v2x/cmd/{vid}", f"{ROOT}/sim/sense/{vid}"
    ack_key, act_key = f"{ROOT}/clock/ack/{vid}", f"{ROOT}/sim/action/{vid}"
    expected: Counter = Counter()
    with _running(["vehicle_agent.process", "--config-json", conf, "--vid", vid, "--lifeline"], log) as agent:
        _alive(agent, wire, f"{ROOT}/alive/agent/{vid}", log)
        for step in range(3):
            t = round(0.1 * step, 1)
            expected += wire.put_all(cmd_key, cmd_garbage(vid, other, rng))
            expected += wire.put_all(sense_key, sense_garbage(vid, other, rng))
            expected += wire.put_all(f"{ROOT}/clock/tick/act", tick_garbage("act"))
            # a valid Tick(act) of a step it never sensed: ignored, and the real one still counts
            wire.put(f"{ROOT}/clock/tick/act", pack(tick_map(10**6 + step, 1e5, "act", {})))
            wire.delete(cmd_key)
            expected["delete"] += 1
            # it still answers its sensing with an Ack and a BSM
            wire.put(sense_key, pack(sense_map(vid, step, t)))
            ack = wire.wait_reply(ack_key, lambda m, k=step: m.get("step") == k)
            assert ack["t"] == "ack" and ack["phase"] == "sense" and ack["sender"] == vid and ack["seq"] == step
            bsm = wire.wait_reply(f"{ROOT}/v2x/bsm/{vid}", lambda m, k=step: m.get("seq") == k)
            assert bsm["vid"] == vid and bsm["sim_time"] == t
            # a valid command at step 0 only; the forged ones (other vid, NaN, out of range) never apply
            expect = {}
            if step == 0:
                wire.put(cmd_key, pack(cmd_map(vid, 0, accel=-1.0, t=t)))
                expect = {vid: 0}
            wire.put(f"{ROOT}/clock/tick/act", pack(tick_map(step, t, "act", expect)))
            act = wire.wait_reply(act_key, lambda m, k=step: m.get("step") == k)
            assert act["t"] == "action" and act["mode"] == "commanded" and act["cmd_seq"] == 0
            assert act["accel"] == -1.0 and act["cmd_age_s"] == pytest.approx(t)
            # a second Tick(act) of the step (the harness's, after a late RSU) is not acted on again
            wire.put(f"{ROOT}/clock/tick/act", pack(tick_map(step, t, "act", {})))
            assert agent.poll() is None
        time.sleep(0.5)
        assert _finish(agent) == 0, log.read_text()[-2000:]
    assert sorted(m["step"] for k, m in wire.got if k == act_key) == [0, 1, 2]
    lines = [json.loads(x) for x in stats_file.read_text().splitlines()]
    assert len(lines) == 1 and lines[0]["vid"] == vid
    st = lines[0]
    assert st["rejected_by_reason"] == dict(expected)
    assert st["rejected"] == sum(expected.values()) > 100
    assert st["downlink"]["received"] == st["downlink"]["delivered"] == 1  # only the one valid command
    assert st["uplink"]["sent"] == 3 and st["missing_cmds"] == 0


@pytest.mark.timeout(120)
def test_agent_answers_a_step_whose_command_never_comes_before_the_harness_gives_up_on_it(wire, tmp_path):
    """Tick(act) names a command that never arrives (an RSU killed between its Tick and its batched
    commands): the agent counts it missing and answers on its own law after CMD_WAIT_S, well
    inside the harness's LOCKSTEP_SILENT_S (both 5 s once: the healthy agent lost the race and was
    killed as hung)."""
    from sim_harness.closed_loop import LOCKSTEP_SILENT_S
    from vehicle_agent.node import CMD_WAIT_S

    vid = "m000042"
    stats_file = tmp_path / "agent_stats.jsonl"
    log = tmp_path / "agent.log"
    conf = json.dumps({"connect": [wire.endpoint], "stats_file": str(stats_file)})
    with _running(["vehicle_agent.process", "--config-json", conf, "--vid", vid, "--lifeline"], log) as agent:
        _alive(agent, wire, f"{ROOT}/alive/agent/{vid}", log)
        wire.put(f"{ROOT}/sim/sense/{vid}", pack(sense_map(vid, 0, 0.0)))
        wire.wait_reply(f"{ROOT}/clock/ack/{vid}", lambda m: m.get("step") == 0)
        t0 = time.monotonic()
        wire.put(f"{ROOT}/clock/tick/act", pack(tick_map(0, 0.0, "act", {vid: 7})))
        act = wire.wait_reply(f"{ROOT}/sim/action/{vid}", lambda m: m.get("step") == 0, timeout=LOCKSTEP_SILENT_S + 5)
        waited = time.monotonic() - t0
        assert act["mode"] != "commanded" and act["cmd_seq"] == -1
        assert CMD_WAIT_S - 0.1 <= waited <= LOCKSTEP_SILENT_S - 2.0, waited
        assert _finish(agent) == 0, log.read_text()[-2000:]
    (st,) = [json.loads(x) for x in stats_file.read_text().splitlines()]
    assert st["missing_cmds"] == 1


@pytest.mark.timeout(120)
def test_lockstep_agent_holds_a_delayed_command_until_its_sim_time(wire, tmp_path):
    """Downlink latency 0.2 s, lockstep: a command received at t = 0 is applied at t = 0.2 and not
    before, however long the wall-clock pause between the steps (here past the agent's idle wait)."""
    vid = "r000001"
    log = tmp_path / "agent.log"
    conf = json.dumps({"connect": [wire.endpoint], "impairment": {"downlink": {"latency_s": 0.2}}})
    sense_key, ack_key, act_key = f"{ROOT}/sim/sense/{vid}", f"{ROOT}/clock/ack/{vid}", f"{ROOT}/sim/action/{vid}"
    with _running(["vehicle_agent.process", "--config-json", conf, "--vid", vid, "--lifeline"], log) as agent:
        _alive(agent, wire, f"{ROOT}/alive/agent/{vid}", log)
        modes = {}
        for step in range(3):
            t = round(0.1 * step, 1)
            wire.put(sense_key, pack(sense_map(vid, step, t)))
            wire.wait_reply(ack_key, lambda m, k=step: m.get("step") == k)
            expect = {}
            if step == 0:
                wire.put(f"{ROOT}/v2x/cmd/{vid}", pack(cmd_map(vid, 0, accel=-1.5, t=t, valid_until=2.0)))
                expect = {vid: 0}
            wire.put(f"{ROOT}/clock/tick/act", pack(tick_map(step, t, "act", expect)))
            act = wire.wait_reply(act_key, lambda m, k=step: m.get("step") == k)
            modes[step] = (act["mode"], act["cmd_seq"])
            if step == 1:
                time.sleep(0.6)  # the held command outlives the agent's idle wait (0.2 s wall)
        assert agent.poll() is None, log.read_text()[-2000:]
        assert modes == {0: ("autonomous", -1), 1: ("autonomous", -1), 2: ("commanded", 0)}
        assert _finish(agent) == 0, log.read_text()[-2000:]


@pytest.mark.timeout(120)
def test_realtime_rsu_refuses_a_bsm_dated_in_the_future_and_keeps_deciding(wire, tmp_path):
    """Realtime: the RSU decides once per BSM period, the newest one in. A BSM dated 9e6 s (a forgery,
    a broken clock) once moved that period for good, and the RSU never decided again."""
    out, log = tmp_path / "rsu", tmp_path / "rsu.log"
    epoch = time.time()
    conf = json.dumps({"clock": "realtime", "epoch": epoch, "warm_up_budget_s": 0.0})
    cars = {"m000001": ("main", -600.0, 30.0), "r000001": ("ramp", -300.0, 15.0)}
    with _running(["rsu.process", "--connect", wire.endpoint, "--config-json", conf, "--out", str(out),
                   "--lifeline"], log) as rsu:
        _alive(rsu, wire, f"{ROOT}/alive/rsu", log)
        periods = 0
        t0 = math.ceil((time.time() - epoch) * 10) / 10 + 0.2
        for k in range(30):  # 3 s of 10 Hz BSMs on the RSU's own clock
            t = round(t0 + 0.1 * k, 1)
            time.sleep(max(0.0, epoch + t - time.time()))
            for vid, (origin, s0, v) in cars.items():
                wire.put(f"{ROOT}/v2x/bsm/{vid}", pack(bsm_map(vid, k, t, origin=origin, s=s0 + v * k * 0.1, speed=v)))
            periods += 1
            if k == 5:
                poison = bsm_map("m000001", 2**62, 9e6, s=-600.0)
                wire.put(f"{ROOT}/v2x/bsm/m000001", pack(poison))
        time.sleep(0.5)
        assert _finish(rsu) == 0, log.read_text()[-2000:]
    stats = json.loads((out / "rsu_stats.json").read_text())
    assert stats["rejected"] == {"future": 1}
    assert stats["compute_ms"]["n"] >= periods - 3  # one decision per period to the end (old: 6)


@pytest.mark.timeout(120)
def test_realtime_agent_refuses_a_command_dated_in_the_future(wire, tmp_path):
    """Realtime: a command issued 500 s ahead (age < 0) was fresh for ever, and drove the car."""
    vid = "m000042"
    stats_file, log = tmp_path / "agent_stats.jsonl", tmp_path / "agent.log"
    epoch = time.time()
    conf = json.dumps({"connect": [wire.endpoint], "clock": "realtime", "epoch": epoch, "stats_file": str(stats_file)})
    cmd_key, sense_key, act_key = f"{ROOT}/v2x/cmd/{vid}", f"{ROOT}/sim/sense/{vid}", f"{ROOT}/sim/action/{vid}"
    with _running(["vehicle_agent.process", "--config-json", conf, "--vid", vid, "--lifeline"], log) as agent:
        _alive(agent, wire, f"{ROOT}/alive/agent/{vid}", log)
        now = time.time() - epoch
        wire.put(cmd_key, pack(cmd_map(vid, 2**62, accel=-3.0, t=now + 500.0)))
        wire.put(sense_key, pack(sense_map(vid, 0, now)))
        first = wire.wait_reply(act_key, lambda m: m.get("step") == 0)
        # a genuine command after it is followed (the forgery left no seq behind)
        now = time.time() - epoch
        wire.put(cmd_key, pack(cmd_map(vid, 3, accel=0.5, t=now)))
        wire.put(sense_key, pack(sense_map(vid, 1, now)))
        second = wire.wait_reply(act_key, lambda m: m.get("step") == 1 and m.get("mode") == "commanded")
        time.sleep(0.3)
        assert _finish(agent) == 0, log.read_text()[-2000:]
    assert first["mode"] == "autonomous" and first["cmd_seq"] == -1
    assert second["accel"] == 0.5 and second["cmd_seq"] == 3
    assert not any(m.get("cmd_seq") == 2**62 for k, m in wire.got if k == act_key)
    st = json.loads(stats_file.read_text().splitlines()[0])
    assert st["rejected_by_reason"] == {"future": 1}


def senses_garbage(worker: str, vid: str, rng: random.Random) -> list[tuple[bytes, str]]:
    good = {"t": "senses", "v": 1, "step": 0, "sim_time": 0.0, "worker": worker, "senses": [sense_map(vid, 0, 0.0)]}
    return [
        (pack(good)[:-1], "malformed"),
        (pack(sense_map(vid, 0, 0.0)), "unexpected_type"),  # a lone Sense on the batch key
        (pack({**good, "worker": "w9"}), "key_mismatch"),
        (pack({**good, "senses": [sense_map(vid, 0, 0.0, speed=float("nan"))]}), "nonfinite"),
        (pack({**good, "senses": [sense_map(vid, 0, 0.0)] * 2}), "invalid"),  # the same vehicle twice
        (pack({**good, "senses": [sense_map(vid, 1, 0.1)]}), "invalid"),  # another step inside the batch
        (pack({**good, "senses": {"a": 1}}), "type"),
        (pack(_without(good, "senses")), "missing_field"),
    ] + random_payloads(rng, 4)


@pytest.mark.timeout(180)
def test_pool_worker_rejects_and_counts_garbage_and_keeps_driving_its_agents(wire, tmp_path):
    """Pooled lockstep: one SenseBatch in, one AckBatch and one ActionBatch out per step, while each
    agent keeps its own BSM and command keys; garbage on the batch key is counted by the worker."""
    rng = random.Random(9)
    worker, vids = "w0", ["m000042", "r000007"]
    stats_file = tmp_path / "agent_stats.jsonl"
    log = tmp_path / "pool.log"
    conf = json.dumps({"connect": [wire.endpoint], "stats_file": str(stats_file)})
    senses_key = f"{ROOT}/sim/senses/{worker}"
    expected: Counter = Counter()
    with _running(["vehicle_agent.process", "--config-json", conf, "--pool", worker, "--lifeline"], log) as pool:
        for vid in vids:
            pool.stdin.write(f"spawn {vid}\n".encode())
            pool.stdin.flush()
            _alive(pool, wire, f"{ROOT}/alive/agent/{vid}", log)
        for step in range(3):
            t = round(0.1 * step, 1)
            expected += wire.put_all(senses_key, senses_garbage(worker, vids[0], rng))
            expected += wire.put_all(f"{ROOT}/clock/tick/act", tick_garbage("act"))
            wire.put(f"{ROOT}/clock/tick/act", pack(tick_map(10**6 + step, 1e5, "act", {})))  # not sensed: ignored
            batch = {"t": "senses", "v": 1, "step": step, "sim_time": t, "worker": worker,
                     "senses": [sense_map(v, step, t) for v in vids]}
            wire.put(senses_key, pack(batch))
            acks = wire.wait_reply(f"{ROOT}/clock/ack/{worker}", lambda m, k=step: m.get("step") == k)
            assert acks["t"] == "acks" and acks["phase"] == "sense" and acks["worker"] == worker
            assert [(a["sender"], a["seq"], a["n"]) for a in acks["acks"]] == [(v, step, 1) for v in vids]
            for v in vids:  # each agent on its own V2X key
                bsm = wire.wait_reply(f"{ROOT}/v2x/bsm/{v}", lambda m, k=step: m.get("seq") == k)
                assert bsm["vid"] == v and bsm["sim_time"] == t
            expect = {}
            if step == 0:  # a command to the first agent only
                wire.put(f"{ROOT}/v2x/cmd/{vids[0]}", pack(cmd_map(vids[0], 0, accel=-1.0, t=t)))
                expect = {vids[0]: 0}
            wire.put(f"{ROOT}/clock/tick/act", pack(tick_map(step, t, "act", expect)))
            acts = wire.wait_reply(f"{ROOT}/sim/actions/{worker}", lambda m, k=step: m.get("step") == k)
            assert acts["t"] == "actions" and [a["vid"] for a in acts["actions"]] == vids
            first, second = acts["actions"]
            assert first["mode"] == "commanded" and first["cmd_seq"] == 0 and first["accel"] == -1.0
            assert second["mode"] != "commanded" and second["cmd_seq"] == -1
            wire.put(f"{ROOT}/clock/tick/act", pack(tick_map(step, t, "act", {})))  # a late second one: ignored
            assert pool.poll() is None
        time.sleep(0.5)
        assert _finish(pool) == 0, log.read_text()[-2000:]
    assert sorted(m["step"] for k, m in wire.got if k == f"{ROOT}/sim/actions/{worker}") == [0, 1, 2]
    lines = {x.get("vid", x.get("pool")): x for x in map(json.loads, stats_file.read_text().splitlines())}
    assert set(lines) == {*vids, worker}
    assert lines[worker]["rejected_by_reason"] == dict(expected)
    assert lines[worker]["rejected"] == sum(expected.values()) > 30
    for v in vids:
        assert lines[v]["uplink"]["sent"] == 3 and lines[v]["rejected"] == 0
    assert lines[vids[0]]["downlink"]["delivered"] == 1 and lines[vids[1]]["downlink"]["received"] == 0


# ---------------------------------------------------------------------------------------------
# A whole run under a flood
# ---------------------------------------------------------------------------------------------
FLOOD_VIDS = [f"m{i:06d}" for i in range(0, 40, 3)] + [f"r{i:06d}" for i in range(4)] + ["ghost", "x.1"]


def _flood_items(n: int, rng: random.Random):
    """(key, payload, reason) for n garbage BSMs, cycling through FLOOD_VIDS."""
    count, k = 0, 0
    while True:
        vid, other = FLOOD_VIDS[k % len(FLOOD_VIDS)], FLOOD_VIDS[(k + 1) % len(FLOOD_VIDS)]
        for data, reason in bsm_garbage(vid, other, rng):
            if count == n:
                return
            yield f"{ROOT}/v2x/bsm/{vid}", data, reason
            count += 1
        k += 1


def flood(endpoint: str, result: Path, n: int) -> None:
    """The flooder process: once the RSU is up, publish `n` garbage payloads on BSM keys of real
    and made-up vehicles -- half at once (agents spawning), half once the RSU is commanding
    vehicles (control active) -- and write the counts by the reason each must be rejected for."""
    sys.path.insert(0, str(REPO))
    import zenoh

    from messages.errors import UserError
    from messages.session import open_config, zenoh_config

    end = time.monotonic() + PROC_TIMEOUT_S
    while True:
        try:
            s = open_config(zenoh_config("client", [endpoint]))
            break
        except UserError:
            assert time.monotonic() < end, "the run's router never came up"
            time.sleep(0.05)
    try:
        seen, commanding = threading.Event(), threading.Event()
        tok = s.liveliness().declare_subscriber(f"{ROOT}/alive/rsu", lambda smp: seen.set(), history=True)
        cmds = s.declare_subscriber(f"{ROOT}/v2x/cmd/*", lambda smp: commanding.set())
        assert seen.wait(PROC_TIMEOUT_S), "no RSU"
        rng = random.Random(11)
        pubs, sent = {}, Counter()
        started = time.time()
        cmd_seen = False
        for i, (key, data, reason) in enumerate(_flood_items(n, rng)):
            if i == n // 2:
                cmd_seen = commanding.wait(5 * PROC_TIMEOUT_S)
            if key not in pubs:
                pubs[key] = s.declare_publisher(key, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
                while not pubs[key].matching_status.matching:
                    time.sleep(0.005)
            pubs[key].put(data)
            sent[reason] += 1
            time.sleep(0.003)
        result.write_text(json.dumps({"sent": dict(sent), "started": started, "ended": time.time(), "cmd_seen": cmd_seen}))
        cmds.undeclare()
        tok.undeclare()
        for p in pubs.values():
            p.undeclare()
    finally:
        s.close()


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_a_run_flooded_with_garbage_bsms_completes_unchanged(tmp_path):
    import pyarrow.parquet as pq

    from messages.session import free_port, loopback_endpoint

    endpoint = loopback_endpoint(free_port())
    zcfg = tmp_path / "router.json5"
    zcfg.write_text(json.dumps({"listen": {"endpoints": [endpoint]}}))  # the run's router, at a port we know
    out, ref = tmp_path / "flooded", tmp_path / "reference"
    base = [sys.executable, "-m", "sim_harness.cli", "run", "--scenario", "scenario1", "--duration", "30",
            "--seed", "3"]
    run = subprocess.Popen([*base, "--strategy", "optimal_control", "--out", str(out), "--opt", f"zenoh_config={zcfg}"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(), cwd=REPO)
    result = tmp_path / "flood.json"
    flooder = subprocess.Popen([sys.executable, __file__, "--flood", endpoint, str(result), "400"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=_env(), cwd=REPO)
    try:
        f_out, _ = flooder.communicate(timeout=300)
        assert flooder.returncode == 0, f_out.decode()[-2000:]
        r_out, r_err = run.communicate(timeout=500)
    finally:
        for p in (flooder, run):
            if p.poll() is None:
                p.kill()
                p.wait()
    assert run.returncode == 0, r_err.decode()[-3000:]
    flood_info = json.loads(result.read_text())
    sent = flood_info["sent"]
    s = json.loads((out / "summary.json").read_text())
    assert s["run"]["partial"] is False and s["run"]["simulated_s"] == 30.0
    assert s["run"]["router"] == endpoint
    assert flood_info["cmd_seen"]  # half the flood arrived while the RSU was commanding vehicles
    assert flood_info["ended"] < (out / "summary.json").stat().st_mtime
    rej = s["v2x"]["rejected"]
    assert sum(sent.values()) == 400
    assert rej["rsu"] == sent  # every garbage payload rejected by the RSU and counted by reason
    assert rej["harness"] == {} and rej["agents"] == 0  # nobody else listens on the BSM keys
    assert s["safety"]["collisions"] == 0
    v = s["v2x"]
    assert v["bsm_sent"] == v["bsm_received"] == v["bsm_delivered"] > 0  # no valid BSM lost or displaced
    assert s["control"]["fallback_steps"] == 0
    # the garbage changed nothing: the same trajectories as the same controllers in one process, no Zenoh
    p = subprocess.run([*base, "--strategy", "optimal_control_inproc", "--out", str(ref)], capture_output=True,
                       env=_env(), cwd=REPO, timeout=300)
    assert p.returncode == 0, p.stderr.decode()[-2000:]
    cols = ["step", "vid", "x", "y", "speed", "accel", "mode"]
    a = pq.read_table(out / "trajectories.parquet", columns=cols)
    b = pq.read_table(ref / "trajectories.parquet", columns=cols)
    assert a.num_rows == b.num_rows > 0 and a.equals(b)


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--flood":
        flood(sys.argv[2], Path(sys.argv[3]), int(sys.argv[4]))
        sys.exit(0)
    sys.exit(f"usage: {sys.argv[0]} --flood ENDPOINT RESULT N")
