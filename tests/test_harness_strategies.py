"""Baselines: the ramp meter's release rate, the ALINEA law, strategy loading and options."""

from __future__ import annotations

import socket
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pyarrow.parquet as pq
import pytest

from messages.errors import UserError
from messages.session import free_port
from sim_harness import strategies as S
from sim_harness.runner import run_scenario
from sim_harness.scenario import Phase, load_scenario


def _releases_from_truth(path):
    """Times at which a vehicle is first seen past the stop line after being on `ramp`."""
    t = pq.read_table(path, columns=["t", "vid", "edge"]).to_pydict()
    on_ramp, out = set(), []
    for tt, v, e in zip(t["t"], t["vid"], t["edge"]):
        if e == "ramp":
            on_ramp.add(v)
        elif v in on_ramp:
            on_ramp.discard(v)
            out.append(tt)
    return np.sort(np.asarray(out))


@pytest.mark.parametrize("rate", [400.0, 720.0])
def test_ramp_meter_releases_at_the_configured_rate(tmp_path, rate):
    sc = load_scenario("scenario1")
    sc = replace(sc, phases=(Phase(150.0, 600.0, 1000.0),))  # ramp demand above the rate: a queue forms
    summary = run_scenario(sc, "ramp_metering", 2, tmp_path, duration_s=150.0, progress=False,
                           options={"rate_veh_h": rate})
    rel = _releases_from_truth(tmp_path / "trajectories.parquet")
    cycle = 3600.0 / rate
    ts = np.genfromtxt(tmp_path / "timeseries.csv", delimiter=",", names=True)
    t_queue = ts["t"][np.argmax(ts["ramp_queue_veh"] >= 2)]  # a standing queue at the meter
    queued = rel[rel > t_queue + cycle]  # from then on, every green releases exactly one car
    gaps = np.diff(queued)
    assert gaps.size >= 5
    assert np.all(np.abs(gaps - cycle) <= 0.2 + 1e-9), gaps
    met = summary["metering"]
    assert met["max_releases_per_green"] == 1
    assert met["releases"] == rel.size
    assert summary["ramp"]["queue_max_veh"] >= 3


def test_ramp_metering_uses_q_suggested(tmp_path):
    sc = load_scenario("scenario2").with_duration(60.0, scale=True)  # 30 s per phase
    summary = run_scenario(sc, "ramp_metering", 1, tmp_path, duration_s=60.0, progress=False)
    sched = summary["metering"]["rate_schedule"]
    assert sched[0] == {"t": 0.0, "rate_veh_h": 240.0}  # 1800 - 1600 -> min rate 240
    assert sched[1]["rate_veh_h"] == 500.0 and sched[1]["t"] == pytest.approx(30.0)  # min(600, ramp 500)


class _FakeWorld:
    """Just enough World for the ALINEA law: scripted loop occupancies."""

    def __init__(self, occ):
        self.t = 0.0
        self.occ = occ
        self.edge_names = ["ramp"]
        self.v_max = 32.99
        self.frame = SimpleNamespace(ids=[], edge=np.zeros(0, np.int16))
        self.signal = []

    def set_meter(self, state):
        self.signal.append(state)

    def detector_occupancy_pct(self):
        return np.asarray(self.occ(self.t))


def test_alinea_law():
    sc = load_scenario("scenario1")
    occ = lambda t: [4.0, 8.0] if t <= 10.0 else [30.0, 30.0]  # noqa: E731
    w = _FakeWorld(occ)
    ctx = S.RunContext(sc, 1, None, "x", "alinea", 30.0, 0.5,
                       S.resolve_options(S.Alinea, "alinea", {"interval_s": 10.0, "target_occupancy_pct": 10.0}))
    a = S.Alinea()
    a.start(w, ctx)
    r0 = a.meter.rate
    assert r0 == 240.0
    for k in range(60):
        a.before_step(w)
        w.t = round((k + 1) * 0.5, 6)
        a.after_step(w, None)
    log = a.log
    assert [u["t"] for u in log] == [10.0, 20.0, 30.0]
    # r(k) = r(k-1) + K_R (o* - o), o = mean over the interval of the lanes' mean
    assert log[0]["occupancy_pct"] == pytest.approx(6.0)
    assert log[0]["rate_veh_h"] == pytest.approx(min(max(r0 + 70.0 * (10.0 - 6.0), 240.0), 900.0))
    assert log[1]["occupancy_pct"] == pytest.approx(30.0)
    assert log[1]["rate_veh_h"] == pytest.approx(max(log[0]["rate_veh_h"] + 70.0 * (10.0 - 30.0), 240.0))
    assert log[2]["rate_veh_h"] == 240.0  # clamped at the meter minimum
    assert "G" in w.signal and "r" in w.signal


def test_critical_occupancy():
    v = load_scenario("scenario1").vehicle
    # Krauss: occupancy at capacity = L / (v tau + minGap + L)
    assert S.critical_occupancy_pct(v, 32.99) == pytest.approx(100 * 5.0 / (32.99 * 1.75 + 2.5 + 5.0))
    idm = replace(v, car_follow_model="IDM", headway_s=1.5, min_gap_m=2.0)
    o = S.critical_occupancy_pct(idm, 32.99)
    # IDM with these values peaks at ~1833 veh/h near 18.6 m/s: k = q / v
    assert o == pytest.approx(100 * 1833 / 3600 / 18.6 * 5.0, rel=0.02)


def test_strategy_loading_and_options():
    assert S.load_strategy("no_control") is S.NoControl
    with pytest.raises(UserError) as exc:
        S.load_strategy("zipper")
    assert exc.value.field == "--strategy" and "no_control" in exc.value.expected
    try:
        S.load_strategy("optimal_control")
    except UserError as exc:  # until the closed loop exists: a clear error, not a traceback
        assert "optimal_control" in str(exc)
    with pytest.raises(UserError) as exc:
        S.resolve_options(S.RampMetering, "ramp_metering", {"speed": 3})
    assert "rate_veh_h" in exc.value.expected
    with pytest.raises(UserError):
        S.resolve_options(S.RampMetering, "ramp_metering", {"rate_veh_h": "fast"})
    assert S.resolve_options(S.RampMetering, "ramp_metering", {"rate_veh_h": "450"}) == {"rate_veh_h": 450.0}


def test_only_the_rsus_tick_of_the_awaited_step_answers_it():
    """The harness learns that the RSU has decided from the RSU's Tick(act) to the agents; a late one
    of an earlier step (after the harness gave up on it and sent its own) must not answer the next."""
    from messages.schema import Tick
    from sim_harness.closed_loop import OptimalControlStrategy, _Inbox

    h = object.__new__(OptimalControlStrategy)  # the callback alone, no processes
    h.inbox = _Inbox()
    h.inbox.deciding = 8
    h._on_act_tick("ecoramp/sr91/clock/tick/act", Tick(step=7, sim_time=0.7, phase="act", expect={"m1": 3}))
    assert not h.inbox.rsu_answered
    h._on_act_tick("ecoramp/sr91/clock/tick/act", Tick(step=8, sim_time=0.8, phase="act", expect={"m1": 4}))
    assert h.inbox.rsu_answered


@pytest.mark.parametrize("strategy, opt, field, words", [
    ("optimal_control", {"placement": "bogus"}, "--opt placement", "process, pooled"),
    ("optimal_control", {"policy": "random"}, "--opt policy", "optimal, fcfs"),
    ("optimal_control", {"clock": "sundial"}, "--opt clock", "lockstep, realtime"),
    ("optimal_control", {"speed": "0"}, "--opt speed", "> 0"),
    ("optimal_control", {"workers": "0"}, "--opt workers", "[1, 64]"),
    ("optimal_control", {"placement": "pooled", "workers": -1}, "--opt workers", "[1, 64]"),
    ("optimal_control", {"pool_cmd": "ssh b ecoramp agent"}, "--opt pool_cmd", "placement=pooled"),
    ("optimal_control", {"placement": "pooled", "pool_cmd": "/nonexistent/ecoramp agent"}, "--opt pool_cmd", "program exists"),
    ("optimal_control", {"restart_rsu_after": 5}, "--opt restart_rsu_after", "kill_rsu_at"),
    ("optimal_control", {"router_listen": "bogus"}, "--opt router_listen", "Zenoh endpoints"),
    ("optimal_control", {"zenoh_config": "/nonexistent/z.json5"}, "--opt zenoh_config", "Zenoh JSON5 config"),
    # parsed by Zenoh, but no router could listen there: probed before the run directory is touched
    ("optimal_control", {"router_listen": "tcp/127.0.0.1:99999"}, "--opt router_listen", "can listen on"),
    ("optimal_control", {"router_listen": "tcp/192.0.2.1:FREE"}, "--opt router_listen", "can listen on"),
    ("optimal_control", {"router_listen": "tcp/127.0.0.1:0"}, "--opt router_listen", "port 0"),  # binds; nobody can dial it
    ("optimal_control", {"zenoh_config": "LISTEN_FILE"}, "--opt zenoh_config", "can listen on"),
    # options that would be taken and do nothing
    ("optimal_control", {"speed": 3.0}, "--opt speed", "clock=realtime"),
    ("optimal_control", {"workers": 4}, "--opt workers", "placement=pooled"),
    # a pooled agent has no process of its own to kill or freeze
    ("optimal_control", {"placement": "pooled", "kill_agent_at": 20}, "--opt kill_agent_at", "placement=process"),
    ("optimal_control", {"placement": "pooled", "freeze_agent_at": 20}, "--opt freeze_agent_at", "placement=process"),
    # the user's key and unit, not messages.impairment's (uplink.latency_s, in s)
    ("optimal_control", {"uplink_latency_ms": -100}, "--opt uplink_latency_ms", "[0, 60000] ms"),
    ("optimal_control_inproc", {"downlink_jitter_ms": 1e9}, "--opt downlink_jitter_ms", "[0, 60000] ms"),
    ("optimal_control_inproc", {"uplink_loss_rate": 2}, "--opt uplink_loss_rate", "[0, 1)"),
    # said in ms, as given (messages.impairment said "<= latency_s (0.02) ..., got 0.05")
    ("optimal_control_inproc", {"uplink_jitter_dist": "uniform", "uplink_jitter_ms": 50, "uplink_latency_ms": 20},
     "--opt uplink_jitter_ms", "<= uplink_latency_ms (20) for uniform jitter (delay = latency +- jitter) 50"),
    ("optimal_control", {"downlink_jitter_dist": "uniform", "downlink_jitter_ms": 30}, "--opt downlink_jitter_ms",
     "<= downlink_latency_ms (0)"),
    ("optimal_control_inproc", {"fallback": 2}, "--opt fallback", "a boolean"),
    ("optimal_control_inproc", {"cmd_timeout_s": 0}, "--opt cmd_timeout_s", "(0, 60]"),
    # TOML literals (--opt speed=inf is read as one): they passed the > 0 test, then the run failed
    ("optimal_control", {"speed": float("inf")}, "--opt speed", "finite"),
    ("optimal_control", {"cmd_timeout_s": 61.0}, "--opt cmd_timeout_s", "(0, 60]"),
    ("optimal_control_inproc", {"cmd_timeout_s": float("inf")}, "--opt cmd_timeout_s", "(0, 60]"),
    # baselines: the meter's range is the scenario's (it used to be checked once the run had started)
    ("ramp_metering", {"rate_veh_h": -5}, "--opt rate_veh_h", "[240, 900] veh/h"),
    ("ramp_metering", {"rate_veh_h": 5000}, "--opt rate_veh_h", "[240, 900] veh/h"),
    ("alinea", {"gain_veh_h": -5}, "--opt gain_veh_h", "0 for the scenario's"),
    ("alinea", {"interval_s": -1}, "--opt interval_s", "0 for the scenario's"),
    ("alinea", {"target_occupancy_pct": -3}, "--opt target_occupancy_pct", "0 for the scenario's"),
    # the scenario's own [alinea] bounds (they passed: an occupancy of 150 %, a 0.05 s period)
    ("alinea", {"target_occupancy_pct": 150}, "--opt target_occupancy_pct", "in (0, 100]"),
    ("alinea", {"interval_s": 0.05}, "--opt interval_s", ">= 1"),
])
def test_bad_option_values_fail_before_the_run_directory_is_touched(tmp_path, strategy, opt, field, words):
    """A typo aimed at an existing run directory must not clear it: every option check runs in
    resolve_options, before run_scenario deletes the previous run's outputs or starts SUMO."""
    (tmp_path / "summary.json").write_text("{\"previous\": true}")
    if "FREE" in opt.get("router_listen", ""):  # a free port number (never a fixed one) on an address not ours
        opt = {**opt, "router_listen": opt["router_listen"].replace("FREE", str(free_port()))}
    if opt.get("zenoh_config") == "LISTEN_FILE":  # a config file whose listen endpoint is taken
        with socket.socket() as taken:
            taken.bind(("127.0.0.1", 0))
            taken.listen()
            zfile = tmp_path.parent / f"{tmp_path.name}-z.json5"
            zfile.write_text('{listen: {endpoints: ["tcp/127.0.0.1:%d"]}}' % taken.getsockname()[1])
            _fails_untouched(tmp_path, strategy, {"zenoh_config": str(zfile)}, field, words)
        return
    _fails_untouched(tmp_path, strategy, opt, field, words)


def _fails_untouched(tmp_path, strategy, opt, field, words):
    with pytest.raises(UserError) as exc:
        run_scenario(load_scenario("scenario1"), strategy, 1, tmp_path, duration_s=5.0, options=opt)
    assert exc.value.field == field and words in f"{exc.value.expected} {exc.value.got}", str(exc.value)
    assert (tmp_path / "summary.json").read_text() == "{\"previous\": true}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_a_string_option_keeps_text_that_looks_like_a_literal():
    """`--opt pool_cmd=false` is parsed as TOML first (False); a str option takes the text back."""
    cls = S.load_strategy("optimal_control")
    got = S.resolve_options(cls, "optimal_control", {"placement": "pooled", "pool_cmd": False})
    assert got["pool_cmd"] == "false"
    assert S.convert_option("--opt x", str, 12) == "12" and S.convert_option("--opt x", str, 1.5) == "1.5"


def test_rsu_config_of_a_partial_option_set_uses_the_default_command_validity(tmp_path):
    """benchmarks/bench_closed_loop.py's rig builds the RSU's config from {"policy": ...} alone."""
    from sim_harness.closed_loop import rsu_config

    ctx = S.RunContext(load_scenario("scenario1"), 1, tmp_path, "rig", "optimal_control", 60.0, 0.1, {"policy": "optimal"})
    assert rsu_config(ctx)["cmd_validity_s"] == 0.3
    full = S.resolve_options(S.load_strategy("optimal_control"), "optimal_control", {"cmd_timeout_s": "0.5"})
    assert rsu_config(replace(ctx, options=full))["cmd_validity_s"] == 0.5
    assert rsu_config(ctx)["control"]["order_checks"] == 0  # the paper's choice unless asked
    checked = S.resolve_options(S.load_strategy("optimal_control"), "optimal_control", {"order_checks": "8"})
    conf = rsu_config(replace(ctx, options=checked))
    from rsu.controller import ControlConfig

    assert ControlConfig.from_dict(conf["control"]).order_checks == 8  # as the RSU process builds it


def test_merged_rsu_stats_add_counts_keep_maxima_and_take_the_newest_state():
    """A restarted RSU counts from zero: the run's figures are both processes' together."""
    from sim_harness.closed_loop import merge_rsu_stats

    first = {"cmd_sent": 100, "uplink": {"received": 500, "pending": 3}, "rejected": {"malformed": 2},
             "lost_notice_ms_max": 40.0, "compute_ms": {"n": 250, "p50": 1.0, "max": 500.0},
             "controller": {"groups": 3, "decisions": 4, "search_ms_sum": 40.0, "search_ms_mean": 10.0,
                            "search_ms_max": 30.0, "leader": "r1"}, "decide_wall_s": {"decide": 2.0}}
    second = {"cmd_sent": 20, "uplink": {"received": 80, "pending": 0}, "rejected": {"future": 1},
              "lost_notice_ms_max": None, "compute_ms": {"n": 50, "p50": 2.0, "max": 100.0},
              "controller": {"groups": 1, "decisions": 1, "search_ms_sum": 60.0, "search_ms_mean": 60.0,
                             "search_ms_max": 60.0, "leader": "r7"}, "decide_wall_s": {"decide": 0.5}}
    first["warm_up_s"], second["warm_up_s"] = 1.6, 0.0  # a restart skips the warm-up
    second["controller"]["leader"] = None
    m = merge_rsu_stats([first, {}, second])  # ({}: a process that wrote nothing)
    assert m["cmd_sent"] == 120 and m["uplink"] == {"received": 580, "pending": 0}
    assert m["rejected"] == {"malformed": 2, "future": 1} and m["lost_notice_ms_max"] == 40.0
    assert m["compute_ms"] == {"n": 50, "p50": 2.0, "max": 100.0}  # a distribution: the newest, whole
    assert m["warm_up_s"] == 1.6
    c = m["controller"]
    assert (c["groups"], c["decisions"], c["search_ms_max"], c["leader"]) == (4, 5, 60.0, None)
    assert c["search_ms_mean"] == pytest.approx(100.0 / 5)
    assert m["decide_wall_s"] == {"decide": 2.5}
    assert merge_rsu_stats([first]) == first and merge_rsu_stats([{}, {}]) == {}


def test_router_endpoint_probe():
    from messages.session import unbindable

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert unbindable(f"tcp/127.0.0.1:{port}") is not None
        assert unbindable(f"tls/127.0.0.1:{port}?prio=1-7") is not None
    assert unbindable(f"tcp/127.0.0.1:{port}?prio=1-7#iface=lo") is None  # metadata and config ignored
    assert unbindable("tcp/127.0.0.1:99999") == "the port must be a number in [0, 65535]"
    assert unbindable(f"tcp/192.0.2.1:{free_port()}") is not None  # not an address of this host
    assert unbindable(f"udp/127.0.0.1:{free_port()}") is None  # left to Zenoh


def test_the_rsu_plans_with_the_scenarios_vehicle_and_gap_min(tmp_path):
    """A changed scenario's Gap_min headway, desired speed and acceleration limits reach the RSU (the
    world, the merge gate and the metrics use them); the paper's scenario gives the paper's values."""
    from sim_harness.closed_loop import rsu_config
    from rsu import params
    from rsu.controller import ControlConfig

    def control(sc):
        ctx = S.RunContext(sc, 1, tmp_path, "r", "optimal_control", 60.0, 0.1, {"policy": "optimal"})
        return ControlConfig.from_dict(rsu_config(ctx)["control"])

    paper = control(load_scenario("scenario1"))
    assert (paper.gap_headway, paper.v_desired, paper.acc_max, paper.acc_min) == (
        params.GAP_HEADWAY, params.V_DESIRED, params.ACC_MAX, params.ACC_MIN)
    assert paper.idm.v0 == params.IDM_V0 and paper.gap_ref_speed == params.GAP_REF_SPEED
    assert paper.safety_brake == -params.ACC_MIN
    base = load_scenario("scenario1")
    sc = replace(base, safety=replace(base.safety, gap_min_headway_s=1.5),
                 vehicle=replace(base.vehicle, desired_speed_mps=30.0, accel_mps2=2.0, decel_mps2=3.5))
    got = control(sc)
    assert (got.gap_headway, got.v_desired, got.idm.v0, got.gap_ref_speed) == (1.5, 30.0, 30.0, 30.0)
    assert (got.acc_max, got.acc_min, got.safety_brake) == (2.0, -3.5, 3.5)
    assert got.search_config().gap_headway == 1.5  # what the search and the tracker check


def test_the_rsu_measures_mainline_density_over_the_modelled_mainline(tmp_path):
    """d_main's window is no longer than the network's upstream mainline: 1000 m over a 600 m one read
    40 % low, and made eq. 4's mainline buffer too long."""
    from sim_harness.closed_loop import rsu_config

    def zones(sc):
        ctx = S.RunContext(sc, 1, tmp_path, "r", "optimal_control", 60.0, 0.1, {"policy": "optimal"})
        return rsu_config(ctx)["control"]["zones"]

    base = load_scenario("scenario1")
    assert zones(base)["density_window_m"] == 1000.0  # the paper's (1500 m modelled)
    assert zones(replace(base, network=replace(base.network, upstream_m=600.0)))["density_window_m"] == 600.0


def test_a_timeout_below_the_step_is_refused_on_a_delayed_downlink(tmp_path):
    """At --step 0.5 a command delayed 10 ms is taken in at the next step, 0.5 s old: with the 0.3 s
    timeout every one was stale and control all fallback. Refused before the directory is touched."""
    (tmp_path / "summary.json").write_text("{\"previous\": true}")
    for strategy in ("optimal_control", "optimal_control_inproc"):
        with pytest.raises(UserError) as exc:
            run_scenario(load_scenario("scenario1"), strategy, 1, tmp_path, duration_s=5.0, step_s=0.5,
                         options={"downlink_latency_ms": 10.0})
        assert exc.value.field == "--opt cmd_timeout_s" and ">= the step (0.5 s)" in exc.value.expected
        assert exc.value.got == 0.3
    assert (tmp_path / "summary.json").read_text() == "{\"previous\": true}"
    # passed: a timeout of a step, no delay, jitter at the default step, and realtime (an agent acts again as
    # soon as a command is due, at its downlink age)
    for opts, step in (({"downlink_latency_ms": 10.0, "cmd_timeout_s": 0.5}, 0.5), ({}, 0.5),
                       ({"downlink_jitter_ms": 10.0}, 0.1), ({"downlink_latency_ms": 10.0, "clock": "realtime"}, 0.5)):
        cls = S.load_strategy("optimal_control")
        cls.check_run(S.resolve_options(cls, "optimal_control", opts), load_scenario("scenario1"), step)


@pytest.mark.parametrize(("word", "value"), [(w, yes) for pair in S._BOOL_WORDS for w, yes in zip(pair, (True, False))]
                         + [("TRUE", True), ("Off", False)])
def test_every_boolean_word_the_message_offers_is_taken(word, value):
    """`--opt fallback=WORD` for each word the error message lists: through parse_opts (a TOML reading
    first: 1 and 0 came back as integers and were refused, against the message's "1/0")."""
    from sim_harness.run_cmd import parse_opts

    cls = S.load_strategy("optimal_control_inproc")
    got = S.resolve_options(cls, "optimal_control_inproc", parse_opts([f"fallback={word}"]))
    assert got["fallback"] is value
