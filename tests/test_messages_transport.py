"""Real Zenoh on loopback: session set-up, a router plus two OS processes (subprocess, not fork)
exchanging BSMs and commands with impairment on, and the `ecoramp bus tap` CLI.

This file is also the program the two processes run: `python THIS_FILE vehicle|rsu ...`.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

HERE = Path(__file__).resolve()
SITE = "mp"
VID = "veh.1"
SEED = 2024
N_BSM = 400
CMD_WINDOW = 0.15  # s, valid_until - issued_at of each command
SPEC = {
    "uplink": {"latency_s": 0.05, "jitter_s": 0.02, "jitter_dist": "uniform", "loss": "gilbert_elliott",
               "loss_rate": 0.2, "burst_len": 3},
    "downlink": {"latency_s": 0.1, "jitter_s": 0.05, "jitter_dist": "normal", "loss": "bernoulli", "loss_rate": 0.1},
}
TIMEOUT = 30.0  # s, per wait inside the child processes


# ---- the two processes ---------------------------------------------------------------------------


def _bsm(k: int):
    from messages import j2735
    from messages.schema import Bsm

    t = 0.1 * k
    return Bsm(msg_cnt=k % 128, temp_id=j2735.temp_id(VID, SEED), sec_mark=j2735.sec_mark(t), vid=VID, x=10.0 + k,
               y=0.0, s=-500.0 + 3.0 * k, edge="main_in", lane=0, origin="main", speed=30.0, heading=90.0,
               accel=0.0, length=4.8, width=1.8, sim_time=t, wall_time=time.time(), seq=k)


def vehicle_main(connect: str) -> dict:
    """Publish N BSMs (uplink), receive commands through the downlink model, report counters."""
    from messages import keys
    from messages.impairment import ImpairmentSpec, LinkCounters, link_models
    from messages.schema import AccelCommand, Ack
    from messages.session import open_session
    from messages.transport import ImpairedSubscriber, Publisher, Subscriber

    _, down = link_models(ImpairmentSpec.from_dict(SPEC), SEED)
    rsu_done: list[Ack] = []
    with open_session("client", connect=[connect]) as s:
        cmds = ImpairedSubscriber(s, keys.cmd(SITE, VID), down, expect=AccelCommand, clock="sim")
        acks = Subscriber(s, keys.ack(SITE, "rsu"), lambda k, m: rsu_done.append(m), expect=Ack)
        token = s.liveliness().declare_token(keys.alive_agent(SITE, VID))
        up_counters = LinkCounters()
        bsm_pub = Publisher(s, keys.bsm(SITE, VID), counters=up_counters)
        assert bsm_pub.wait_matched(TIMEOUT), "RSU never subscribed"
        for k in range(N_BSM):
            bsm_pub.put(_bsm(k))
            if k % 50 == 0:
                time.sleep(0.005)  # let commands interleave with BSMs
        Publisher(s, keys.ack(SITE, VID)).put(Ack(step=N_BSM, phase="act", sender=VID, seq=N_BSM - 1, n=N_BSM))
        end = time.monotonic() + TIMEOUT
        while not rsu_done and time.monotonic() < end:
            time.sleep(0.002)
        assert rsu_done, "no final ack from the RSU"
        last = rsu_done[0].seq
        assert cmds.wait_for({VID: last}, TIMEOUT), "commands missing"
        # the RSU's two bad payloads came before its final ack, but on another key: another callback
        # thread, so the ack can be handled first; wait (bounded) for the command subscriber to catch up
        end = time.monotonic() + TIMEOUT
        while sum(cmds.rejects.as_dict().values()) < 2 and time.monotonic() < end:
            time.sleep(0.002)
        delivered = []
        while (due := cmds.inbox.next_due()) is not None:  # the vehicle's clock walks through due times
            delivered += [c.seq for c in cmds.pop_due(due)]
        out = {"uplink": up_counters.as_dict(), "downlink": cmds.counters.as_dict(), "delivered_cmds": delivered,
               "rejects": cmds.rejects.as_dict(), "rsu_cmds": rsu_done[0].n}
        token.undeclare()
        acks.close()
    return out


def rsu_main(connect: str) -> dict:
    """Receive BSMs through the uplink model; answer each delivered BSM with a command."""
    from messages import keys
    from messages.codec import encode
    from messages.impairment import ImpairmentSpec, LinkCounters, link_models
    from messages.schema import Ack, AccelCommand, Bsm, Tick
    from messages.session import open_session
    from messages.transport import ImpairedSubscriber, Publisher, PublisherPool, Subscriber
    import zenoh

    up, _ = link_models(ImpairmentSpec.from_dict(SPEC), SEED)
    done: list[Ack] = []
    gone: list[str] = []
    with open_session("client", connect=[connect]) as s:
        bsms = ImpairedSubscriber(s, keys.all_bsm(SITE), up, expect=Bsm, clock="sim")
        acks = Subscriber(s, keys.all_ack(SITE), lambda k, m: done.append(m) if m.sender == VID else None, expect=Ack)
        alive = s.liveliness().declare_subscriber(
            keys.all_alive_agents(SITE), lambda smp: gone.append(str(smp.key_expr)) if smp.kind == zenoh.SampleKind.DELETE else None,
            history=True)
        down_counters = LinkCounters()
        pool = PublisherPool(s, lambda v: keys.cmd(SITE, v), counters=down_counters)
        seq = -1
        delivered: list[int] = []

        def answer(now: float) -> None:
            nonlocal seq
            for b in bsms.pop_due(now):
                delivered.append(b.seq)
                seq += 1
                pool.put(b.vid, AccelCommand(vid=b.vid, accel=-0.5, issued_at=b.sim_time,
                                             valid_until=b.sim_time + CMD_WINDOW, plan_id=1, seq=seq, mode="track"))

        end = time.monotonic() + TIMEOUT
        while not done and time.monotonic() < end:
            answer(0.1 * bsms.received_seq(VID))  # the RSU's clock follows the BSMs' sim time
            time.sleep(0.001)
        assert done, "no final ack from the vehicle"
        assert bsms.wait_for({VID: N_BSM - 1}, TIMEOUT)
        answer(float("inf"))
        raw = pool.publisher(VID)
        raw.put_bytes(b"\xc1 not msgpack")  # two bad payloads on the command key: counted, no crash
        raw.put_bytes(encode(Tick(step=0, sim_time=0.0, phase="act", expect={})))
        Publisher(s, keys.ack(SITE, "rsu")).put(Ack(step=N_BSM, phase="act", sender="rsu", seq=seq, n=seq + 1))
        end = time.monotonic() + TIMEOUT
        while not gone and time.monotonic() < end:  # keep the session until the vehicle has left
            time.sleep(0.005)
        pool.close()
        acks.close()
        alive.undeclare()
        return {"uplink": bsms.counters.as_dict(), "downlink": down_counters.as_dict(), "delivered_bsms": delivered,
                "rejects": bsms.rejects.as_dict(), "vehicle_left": bool(gone)}


# ---- tests -----------------------------------------------------------------------------------------


def _child(role: str, endpoint: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(HERE), role, "--connect", endpoint], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _finish(p: subprocess.Popen, timeout: float = 60.0) -> dict:
    try:
        out, err = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def test_two_processes_exchange_bsms_and_commands_with_impairment():
    from messages.impairment import ImpairmentSpec, link_models
    from messages.session import Router

    with Router() as router:
        rsu = _child("rsu", router.endpoint)
        veh = _child("vehicle", router.endpoint)
        v = _finish(veh)
        r = _finish(rsu)

    # uplink: what the vehicle sent is what the RSU physically received; all accounted for
    assert v["uplink"]["sent"] == N_BSM == r["uplink"]["received"]
    assert r["uplink"]["received"] == r["uplink"]["dropped"] + r["uplink"]["delivered"]
    # downlink: the RSU's commands all arrived; the two bad payloads were rejected, not counted
    assert r["downlink"]["sent"] == v["rsu_cmds"] == v["downlink"]["received"] == len(r["delivered_bsms"])
    assert v["downlink"]["received"] == v["downlink"]["dropped"] + v["downlink"]["delivered"]
    assert v["rejects"] == {"malformed": 1, "unexpected_type": 1}
    assert r["rejects"] == {} and r["vehicle_left"]

    # the fates match the seeded model evaluated here, in a third process
    up, down = link_models(ImpairmentSpec.from_dict(SPEC), SEED)
    assert sorted(r["delivered_bsms"]) == [k for k in range(N_BSM) if not up.lost(VID, k)]
    n_cmd = v["rsu_cmds"]
    cmd_fate = [down.fate(VID, k) for k in range(n_cmd)]
    assert sorted(v["delivered_cmds"]) == [k for k in range(n_cmd) if cmd_fate[k] is not None]
    assert v["downlink"]["late"] == sum(1 for f in cmd_fate if f is not None and f > CMD_WINDOW + 1e-12)
    # sanity of the configured rates on this short run (GE 20 % with bursts: wide bounds)
    assert 0.08 < r["uplink"]["dropped"] / N_BSM < 0.35
    assert v["downlink"]["late"] > 0


# ---- session configuration ---------------------------------------------------------------------


def test_config_defaults_and_file_precedence(tmp_path):
    from messages.errors import UserError
    from messages.session import zenoh_config

    c = zenoh_config("router")
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("scouting/gossip/enabled")) is False
    assert json.loads(c.get_json("scouting/delay")) == 0
    (ep,) = json.loads(c.get_json("listen/endpoints"))
    proto, _, hostport = ep.partition("/")
    host, port = hostport.rsplit(":", 1)
    assert proto == "tcp" and ipaddress.ip_address(host).is_loopback
    # a port the OS handed out (its ephemeral range), not a fixed well-known one
    lo, hi = map(int, Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    assert lo <= int(port) <= hi
    c = zenoh_config("client", connect=["tcp/127.0.0.1:1234"])
    assert json.loads(c.get_json("listen/endpoints")) == []
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1234"]

    f = tmp_path / "z.json5"
    f.write_text('{ // a user file\n mode: "peer", transport: { link: { tx: { lease: 1234 } } },\n'
                 ' scouting: { gossip: { enabled: true } }, connect: { endpoints: ["tcp/127.0.0.1:999"] } }\n')
    c = zenoh_config(None, config_file=str(f))  # the file chooses the mode when the caller does not
    assert json.loads(c.get_json("mode")) == "peer"
    assert json.loads(c.get_json("transport/link/tx/lease")) == 1234  # file beats Zenoh's default
    assert json.loads(c.get_json("scouting/gossip/enabled")) is True  # file beats our default
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False  # our default where the file is silent
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:999"]
    c = zenoh_config("client", connect=["tcp/127.0.0.1:5"], config_file=str(f))  # explicit beats the file
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:5"]

    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    for kwargs, field in [({"config_file": str(bad)}, "zenoh_config"), ({"config_file": str(tmp_path / "none")}, "zenoh_config"),
                          ({"mode": "server"}, "mode"), ({"connect": ["nonsense"]}, "connect"),
                          ({"connect": "tcp/127.0.0.1:1"}, "connect")]:
        with pytest.raises(UserError) as info:
            zenoh_config(**kwargs)
        assert info.value.field == field and "\n" not in str(info.value)
    # Zenoh's own words, whole (they quote the bad value) and where
    wrong = tmp_path / "wrong.json5"
    wrong.write_text('{ scouting: { multicast: { enabled: "nope" } } }')
    with pytest.raises(UserError) as info:
        zenoh_config("client", config_file=str(wrong))
    assert 'invalid type: string "nope", expected a boolean (line 1, column ' in str(info.value)


def test_router_helper_and_unreachable_router():
    from messages.errors import UserError
    from messages.session import Router, free_port, open_session

    with Router() as r:
        assert r.endpoint.startswith("tcp/127.0.0.1:")
        with open_session("client", connect=[r.endpoint]) as s:
            assert not s.is_closed()
        assert s.is_closed()
        with pytest.raises(UserError) as info:
            Router(listen=[r.endpoint]).open()  # port taken
        assert info.value.field == "listen"
    with pytest.raises(UserError) as info:
        with open_session("client", connect=[f"tcp/127.0.0.1:{free_port()}"]):
            pass
    assert info.value.field == "connect"


def test_router_from_a_config_file_listens_where_the_file_says(tmp_path):
    from messages.session import Router, free_port, open_session
    from messages.transport import Publisher, Subscriber
    from messages.schema import Ack

    port = free_port()
    f = tmp_path / "router.json5"
    f.write_text(json.dumps({"listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}))
    got = []
    with Router(config_file=str(f)) as r:
        assert r.endpoint == f"tcp/127.0.0.1:{port}"
        with open_session("client", connect=[r.endpoint]) as a, open_session("client", connect=[r.endpoint]) as b:
            Subscriber(b, "ecoramp/x/clock/ack/*", lambda k, m: got.append((k, m)))
            pub = Publisher(a, "ecoramp/x/clock/ack/rsu")
            assert pub.wait_matched(5)
            msg = Ack(step=1, phase="act", sender="rsu", seq=0, n=1)
            pub.put(msg)
            pub.put(Ack(step=1, phase="act", sender="spoof", seq=0, n=1))  # id differs from key: rejected
            end = time.monotonic() + 5
            while not got and time.monotonic() < end:
                time.sleep(0.01)
    assert got == [("ecoramp/x/clock/ack/rsu", msg)]


def test_subscriber_handler_errors_are_counted_not_raised():
    from messages.schema import Ack
    from messages.session import Router, open_session
    from messages.transport import Publisher, Subscriber

    seen = []

    def handler(key, msg):
        seen.append(msg.step)
        if msg.step == 0:
            raise RuntimeError("boom")

    with Router() as r, open_session("client", connect=[r.endpoint]) as s:
        sub = Subscriber(s, "ecoramp/x/clock/ack/*", handler, expect=Ack)
        pub = Publisher(s, "ecoramp/x/clock/ack/a")
        for step in range(3):
            pub.put(Ack(step=step, phase="act", sender="a", seq=step, n=1))
        end = time.monotonic() + 5
        while len(seen) < 3 and time.monotonic() < end:
            time.sleep(0.01)
    assert seen == [0, 1, 2] and sub.handler_errors == 1


def test_a_lockstep_wait_is_for_the_seq_itself_not_for_any_higher_one():
    """One forged command with a huge seq must not make every later wait for a real one return at
    once (the agent would then act before its command arrived: a step late, nondeterministic)."""
    from messages.schema import AccelCommand
    from messages.session import Router, open_session
    from messages.transport import ImpairedSubscriber, Publisher

    def cmd(seq: int) -> AccelCommand:
        return AccelCommand(vid="a", accel=0.0, issued_at=1.0, valid_until=1.3, plan_id=1, seq=seq, mode="track")

    with Router() as r, open_session("client", connect=[r.endpoint]) as s:
        sub = ImpairedSubscriber(s, "ecoramp/x/v2x/cmd/a", None, expect=AccelCommand, clock="sim")
        pub = Publisher(s, "ecoramp/x/v2x/cmd/a")
        assert pub.wait_matched()
        pub.put(cmd(2**62))
        assert sub.wait_for({"a": 2**62}, 5.0)
        assert not sub.wait_for({"a": 5}, 0.2) and not sub.arrived("a", 5)
        pub.put(cmd(5))
        assert sub.wait_for({"a": 5}, 5.0) and sub.received_seq("a") == 2**62
        sub.close()
        pub.close()


def test_realtime_delays_are_sim_seconds_at_any_speed_factor():
    """At speed 4 a 0.2 s (sim) downlink delay holds a command 0.05 s of wall time: the delay is drawn in
    the run's sim time, as every controller reads it, not in wall seconds (0.2 s wall = 0.8 s sim)."""
    from messages.clock import WallClock
    from messages.impairment import ImpairmentSpec, link_models
    from messages.schema import AccelCommand
    from messages.session import Router, open_session
    from messages.transport import ImpairedSubscriber, Publisher

    clock = WallClock(time.time() - 10.0, 4.0)
    _, down = link_models(ImpairmentSpec.from_dict({"downlink": {"latency_s": 0.2}}), 1)
    with pytest.raises(ValueError, match="WallClock"):
        ImpairedSubscriber(None, "k", down, expect=AccelCommand, clock="wall")
    with Router() as r, open_session("client", connect=[r.endpoint]) as s:
        sub = ImpairedSubscriber(s, "ecoramp/x/v2x/cmd/a", down, expect=AccelCommand, clock="wall", wall=clock)
        pub = Publisher(s, "ecoramp/x/v2x/cmd/a")
        try:
            assert pub.wait_matched()
            t = clock.now()
            pub.put(AccelCommand(vid="a", accel=0.0, issued_at=t, valid_until=t + 0.3, plan_id=1, seq=0, mode="track"))
            assert sub.wait_for({"a": 0}, 5.0)
            arrived = clock.now()
            due = sub.inbox.next_due()
            # sim s on the run's clock: taken in between the put and the test's wake-up (a bound, not a
            # tolerance: at speed 4 a 0.02 s tolerance is 5 ms of wall time, a busy machine's scheduling delay)
            assert t + 0.2 <= due <= arrived + 0.2
            got = []
            while not got:
                got = sub.pop_due()
            assert clock.now() >= due and (clock.now() - arrived) / clock.speed < 0.2  # wall s: well below 0.2
        finally:
            sub.close()
            pub.close()


# ---- the tap CLI against a router in another process ------------------------------------------------

ROUTER_CODE = (
    "import sys, signal\n"
    "from messages.session import Router\n"
    "with Router() as r:\n"
    "    print(r.endpoint, flush=True)\n"
    "    sys.stdin.read()\n"  # until the test closes our stdin
)


@pytest.fixture
def router_process():
    p = subprocess.Popen([sys.executable, "-c", ROUTER_CODE], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        endpoint = p.stdout.readline().strip()
        assert endpoint.startswith("tcp/127.0.0.1:")
        yield endpoint
    finally:
        p.stdin.close()
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    assert p.returncode == 0


def _ecoramp(*args: str) -> list[str]:
    exe = Path(sys.executable).with_name("ecoramp")
    return [str(exe), *args] if exe.exists() else [sys.executable, "-m", "sim_harness.cli", *args]


def test_bus_tap_prints_messages_and_rejects_as_json_lines(router_process):
    from messages import keys
    from messages.schema import Tick
    from messages.session import open_session
    from messages.transport import Publisher

    tap = subprocess.Popen(_ecoramp("bus", "tap", "--connect", router_process, "--site", SITE, "--count", "4", "--alive"),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with open_session("client", connect=[router_process]) as s:
            token = s.liveliness().declare_token(keys.alive_rsu(SITE))
            bsm_pub = Publisher(s, keys.bsm(SITE, VID))
            assert bsm_pub.wait_matched(10)
            bsm_pub.put(_bsm(7))
            Publisher(s, keys.tick(SITE, "sense")).put(Tick(step=3, sim_time=0.3, phase="sense", expect={VID: 7}))
            bsm_pub.put_bytes(b"\x81\xa1t\xa3bsm")  # a map with only a tag
            out, err = tap.communicate(timeout=20)
            token.undeclare()
    finally:
        if tap.poll() is None:
            tap.kill()
            tap.communicate()
    assert tap.returncode == 0, err
    lines = [json.loads(line) for line in out.splitlines()]
    assert len(lines) == 4
    by_type = {line.get("type", "error"): line for line in lines}
    assert by_type["alive"]["key"] == keys.alive_rsu(SITE) and by_type["alive"]["state"] == "up"
    assert by_type["bsm"]["key"] == keys.bsm(SITE, VID) and by_type["bsm"]["msg"]["seq"] == 7
    assert by_type["tick"]["msg"]["expect"] == {VID: 7}
    assert by_type["error"]["error"]["reason"] == "missing_field" and by_type["error"]["bytes"] == 7
    summary = json.loads(err.strip().splitlines()[-1])["tap"]
    assert summary["messages"] == 2 and summary["rejected"] == {"missing_field": 1}


def test_bus_tap_stops_on_duration_and_on_sigint(router_process):
    from messages import keys
    from messages.session import open_session
    from messages.transport import Publisher

    t0 = time.monotonic()
    p = subprocess.run(_ecoramp("bus", "tap", "--connect", router_process, "--duration", "0.5"),
                       capture_output=True, text=True, timeout=20)
    assert p.returncode == 0 and p.stdout == "" and 0.5 <= time.monotonic() - t0 < 15
    p = subprocess.Popen(_ecoramp("bus", "tap", "--connect", router_process), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        with open_session("client", connect=[router_process]) as s:
            probe = Publisher(s, keys.tick(keys.DEFAULT_SITE, "act"))
            assert probe.wait_matched(10)  # the tap is subscribed, i.e. running its loop
            probe.close()
        time.sleep(0.2)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=15)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, err
    assert out == "" and json.loads(err.strip().splitlines()[-1])["tap"]["messages"] == 0


def test_bus_tap_user_errors_are_one_line_exit_2():
    from messages.session import free_port

    for args in (["--connect", f"tcp/127.0.0.1:{free_port()}"], ["--connect", "tcp/127.0.0.1:1", "--site", "a/b"],
                 ["--connect", "tcp/127.0.0.1:1", "--count", "0"], ["--connect", "garbage"]):
        p = subprocess.run(_ecoramp("bus", "tap", *args), capture_output=True, text=True, timeout=20)
        assert p.returncode == 2, (args, p.stderr)
        assert p.stderr.startswith("ecoramp: error: ") and p.stderr.count("\n") == 1, p.stderr
    p = subprocess.run(_ecoramp("bus", "tap", "--help"), capture_output=True, text=True, timeout=20)
    assert p.returncode == 0 and "--connect" in p.stdout and "--duration" in p.stdout


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("role", choices=["vehicle", "rsu"])
    ap.add_argument("--connect", required=True)
    a = ap.parse_args()
    result = vehicle_main(a.connect) if a.role == "vehicle" else rsu_main(a.connect)
    print(json.dumps(result))
    sys.stdout.flush()


def test_zenoh_error_text_is_one_line_with_its_place():
    from messages.session import _one_line

    raw = ('JSON error: Message { msg: "unknown field `mdoe`,\\nexpected one of `mode`, \\"id\\"", '
           'location: Some(Location { line: 3, column: 5 }) } at /root/.cargo/zenoh-config/src/lib.rs:1484.')
    assert _one_line(Exception(raw)) == 'unknown field `mdoe`, expected one of `mode`, "id" (line 3, column 5)'
    assert _one_line(Exception("no route at /root/.cargo/x.rs:9")) == "no route"
    # a bad endpoint: the source location sits inside the message itself
    raw = ('JSON error: Message { msg: "Endpoints must be of the form <protocol>/<address>: banana at '
           '/root/.cargo/git/checkouts/zenoh-9c5/cc8/commons/zenoh-protocol/src/core/endpoint.rs:615.", '
           'location: Some(Location { line: 1, column: 1 }) }')
    assert _one_line(Exception(raw)) == "Endpoints must be of the form <protocol>/<address>: banana (line 1, column 1)"


EXIT_CHILD = """
import sys, threading
from messages.cli import exit_process
from messages.session import Router, open_session
with Router() as r, open_session("client", [r.endpoint], None, None) as s:
    got = threading.Event()
    sub = s.declare_subscriber("ex/k", lambda _sample: got.set())
    s.put("ex/k", b"1")
    assert got.wait(10)
print("buffered, not flushed")
sys.stderr.write("err too")
exit_process(3)
"""


def test_exit_process_keeps_the_exit_code_and_the_buffered_output():
    """Agents and the RSU end with messages.cli.exit_process (no interpreter teardown): output still
    buffered when it is called reaches a pipe, and the code is the process's exit status."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # stdout to a pipe: block-buffered
    proc = subprocess.run([sys.executable, "-c", EXIT_CHILD], capture_output=True, text=True, timeout=60, env=env)
    assert (proc.returncode, proc.stdout, proc.stderr) == (3, "buffered, not flushed\n", "err too")
    # stdout's reader gone (the harness, an ssh channel): still the process's own code, no teardown
    # (sys.exit would give 120 and "Exception ignored ... BrokenPipeError")
    r, w = os.pipe()
    os.close(r)
    try:
        proc = subprocess.run([sys.executable, "-c", EXIT_CHILD], stdout=w, stderr=subprocess.PIPE, text=True,
                              timeout=60, env=env)
    finally:
        os.close(w)
    assert (proc.returncode, proc.stderr) == (3, "err too")
