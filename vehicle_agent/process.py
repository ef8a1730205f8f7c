"""`ecoramp agent`: one vehicle agent as its own OS process (or a pool of them: `--pool`).

A user runs it by hand to put an agent on another host (`--connect tcp/RSU_HOST:PORT`); the harness
spawns it with `--config-json` and `--lifeline`, and controls a pool worker through stdin lines
`spawn VID` / `stop VID`. With `--lifeline`, EOF on stdin (the harness went away) stops it.
"""

from __future__ import annotations

import argparse
import base64
import json
import math
import os
import sys
import threading
from pathlib import Path

from messages.cli import ignore_terminal_interrupt_if_child, process_main, standalone, stop_on_signals

ignore_terminal_interrupt_if_child()  # before the slow imports

from messages import keys
from messages.clock import WallClock
from messages.errors import UserError, check_seed
from messages.impairment import ImpairmentSpec, LinkModel, link_models
from messages.schema import check_cmd_validity
from messages.session import open_session

DEFAULTS = {
    "site": keys.DEFAULT_SITE,
    "connect": None,
    "seed": 0,
    "clock": "lockstep",
    "epoch": None,  # Unix s at sim time 0 (realtime)
    "speed": 1.0,
    "impairment": None,
    "cmd_timeout_s": None,
    "fallback": True,
    "vehicle": None,  # {desired_speed, acc_min, acc_max}, the run's scenario's (None: the paper's)
    "zenoh_config": None,
    "stats_file": None,
}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "agent",
        help="run one CAV agent (BSMs up, commands down, safe fallback)",
        description=(
            "Run the vehicle-level agent of one CAV. It reads its own sensing on sim/sense/<vid>, "
            "publishes BSMs at 10 Hz, follows fresh RSU commands and falls back to IDM car-following "
            "when none is fresh. Point it at the RSU's router with --connect."
        ),
    )
    p.add_argument("--vid", help="vehicle id (as in the simulator)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="router endpoint, e.g. tcp/127.0.0.1:PORT")
    p.add_argument("--site", help=f"site name in the key expressions (default {keys.DEFAULT_SITE})")
    p.add_argument("--seed", type=int, help="run seed (impairment draws, temporary id)")
    p.add_argument("--clock", choices=["lockstep", "realtime"], help="clock mode (default lockstep)")
    p.add_argument("--epoch", type=float, help="realtime: the run's epoch, Unix s at sim time 0 (`ecoramp run` prints it)")
    p.add_argument("--speed", type=float, help="realtime: the run's speed factor, sim s per wall s (default 1)")
    p.add_argument("--cmd-timeout", type=float, dest="cmd_timeout_s", help="s without a fresh command before fallback")
    p.add_argument("--no-fallback", action="store_false", dest="fallback", default=None, help="keep a stale command")
    p.add_argument("--zenoh-config", help="a Zenoh JSON5 config file (overrides the safe defaults)")
    p.add_argument("--config-json", help=argparse.SUPPRESS)
    p.add_argument("--config-b64", help=argparse.SUPPRESS)  # the same, URL-safe base64 (through ssh: no quoting)
    p.add_argument("--pool", metavar="NAME", help=argparse.SUPPRESS)
    p.add_argument("--lifeline", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(func=_cli)


def _cli(args: argparse.Namespace) -> int:
    conf = dict(DEFAULTS)
    if args.config_json:
        conf.update(json.loads(args.config_json))
    if args.config_b64:
        conf.update(json.loads(base64.urlsafe_b64decode(args.config_b64.encode())))
    for k in ("connect", "site", "seed", "clock", "epoch", "speed", "cmd_timeout_s", "fallback", "zenoh_config"):
        v = getattr(args, k)
        if v is not None:
            conf[k] = v
    if not conf["connect"] and not conf["zenoh_config"]:
        raise UserError("--connect", "the RSU router endpoint, e.g. tcp/127.0.0.1:PORT")
    if args.pool is None and not args.vid:
        raise UserError("--vid", "the vehicle id this agent drives")
    if conf["clock"] == "realtime" and not _finite(conf["epoch"]):
        raise UserError("--epoch", "the run's epoch with --clock realtime (Unix s at sim time 0, as `ecoramp run` prints it)",
                        conf["epoch"])
    if not (_finite(conf["speed"]) and conf["speed"] > 0):
        raise UserError("--speed", "a finite speed factor > 0", conf["speed"])
    if conf["cmd_timeout_s"] is not None:
        check_cmd_validity("--cmd-timeout", conf["cmd_timeout_s"])
    check_seed("--seed", conf["seed"])
    _check_vehicle(conf["vehicle"])
    keys.check_id(conf["site"], "--site")
    if args.vid:
        keys.check_id(args.vid, "--vid")
    return run(conf, vids=[args.vid] if args.vid else [], pool=args.pool, lifeline=args.lifeline)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


_VEHICLE_KEYS = {"desired_speed": "m/s > 0", "acc_min": "m/s^2 < 0", "acc_max": "m/s^2 > 0"}


def _check_vehicle(vehicle) -> None:
    if vehicle is None:
        return
    if not isinstance(vehicle, dict) or not set(vehicle) <= set(_VEHICLE_KEYS):
        raise UserError("vehicle", f"a table with keys among {', '.join(_VEHICLE_KEYS)}", vehicle)
    for k, v in vehicle.items():
        if not (_finite(v) and (v < 0 if k == "acc_min" else v > 0)):
            raise UserError(f"vehicle.{k}", f"a finite number, {_VEHICLE_KEYS[k]}", v)


def agent_config(conf: dict, vid: str):
    """The `AgentConfig` of one vehicle from the process's configuration."""
    from vehicle_agent.core import CMD_TIMEOUT_S, AgentConfig

    return AgentConfig(
        vid=vid,
        cmd_timeout_s=CMD_TIMEOUT_S if conf["cmd_timeout_s"] is None else conf["cmd_timeout_s"],
        fallback=bool(conf["fallback"]),
        **(conf["vehicle"] or {}),
    )


def run(conf: dict, vids: list[str], pool: str | None, lifeline: bool) -> int:
    from vehicle_agent.node import AgentNode, PoolDriver

    spec = ImpairmentSpec.from_dict(conf.get("impairment"))
    _, downlink_model = link_models(spec, int(conf["seed"]))
    downlink: LinkModel | None = None if spec.downlink.ideal else downlink_model
    wall = WallClock(conf["epoch"], conf["speed"]) if conf["clock"] == "realtime" else None
    stop = threading.Event()
    stop_on_signals(stop, lifeline)
    nodes: dict[str, AgentNode] = {}
    lock = threading.Lock()
    finishing = threading.Lock()
    connect = conf["connect"] if isinstance(conf["connect"], list) or conf["connect"] is None else [conf["connect"]]

    pooled = pool is not None  # batched plumbing (PoolDriver)
    realtime = conf["clock"] == "realtime"

    with open_session("client", connect, None, conf["zenoh_config"]) as session:
        driver = PoolDriver(session, conf["site"], pool, nodes, lock, clock=wall) if pooled else None

        def start(vid: str) -> None:
            cfg = agent_config(conf, vid)
            with lock:  # the driver takes the lock too: it cannot batch the agent before it is registered
                nodes[vid] = AgentNode(session, conf["site"], cfg, downlink, seed=int(conf["seed"]),
                                       clock_mode=conf["clock"], clock=wall, pooled=pooled,
                                       wake=driver.wake if driver is not None and realtime else None)

        def finish(vid: str) -> None:
            with finishing:  # (the exit waits for a stop the lifeline thread is carrying out)
                with lock:
                    node = nodes.pop(vid, None)
                    if driver is not None:
                        driver.stopped(vid)
                if node is not None:
                    node.close()
                    _report(conf.get("stats_file"), node.stats())

        for vid in vids:
            start(vid)
        if lifeline or pool:
            threading.Thread(target=_read_lifeline, args=(start, finish, stop), daemon=True).start()
        while not stop.wait(0.5):
            if os.getppid() == 1 and lifeline:  # orphaned: the harness died without closing our stdin
                break
        if driver is not None:  # first: no phase may run on an agent being closed
            driver.close()
            _report(conf.get("stats_file"), driver.stats())
        for vid in list(nodes):
            finish(vid)
        with finishing:
            pass
    return 0


def _read_lifeline(start, finish, stop: threading.Event) -> None:
    """Pool control lines on stdin; EOF means the harness is gone."""
    for line in sys.stdin:
        parts = line.split()
        if len(parts) == 2 and parts[0] == "spawn":
            start(parts[1])
        elif len(parts) == 2 and parts[0] == "stop":
            finish(parts[1])
    stop.set()


def _report(path: str | None, stats: dict) -> None:
    """Append this agent's counters as one JSON line (one write: whole lines even with many writers)."""
    if not path:
        return
    line = (json.dumps(stats, sort_keys=True) + "\n").encode()
    try:
        fd = os.open(Path(path), os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    except OSError as exc:  # e.g. a worker on another host: the run directory is the harness's
        print(f"ecoramp agent: stats not written to {path}: {exc.strerror}", file=sys.stderr)
        return
    try:
        os.write(fd, line)
    finally:
        os.close(fd)


def main(argv: list[str] | None = None) -> int:
    return standalone("agent", register, argv)


if __name__ == "__main__":
    process_main(main)
