"""`ecoramp bus tap`: print what is on the wire, one JSON line per message.

Subscribes in client mode to a router and prints, for each sample,
`{"key": ..., "type": "bsm", "rx_wall": <s since epoch>, "msg": {...}}`; a payload the codec
rejects is printed as `{"key": ..., "error": {"field", "reason", "detail"}, "bytes": n}` and
counted. With --alive, liveliness tokens appear as `{"key": ..., "type": "alive", "state": "up"|"down"}`.
Stops on Ctrl-C, SIGTERM, --count or --duration, closes the session, and prints a summary
(`{"tap": {"messages": n, "rejected": {...}}}`) to stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import signal
import sys
import time
from typing import Any

import msgspec

from messages import keys
from messages.cli import stdout_to_devnull
from messages.codec import CodecError, RejectCounter, decode
from messages.errors import UserError
from messages.schema import tag_of

_STOP = object()


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    bus = subparsers.add_parser(
        "bus",
        help="inspect the Zenoh bus (tap)",
        description="Tools for the Zenoh bus the RSU, the agents and the harness share.",
    )
    sub = bus.add_subparsers(dest="bus_command", metavar="BUS_COMMAND")
    tap = sub.add_parser(
        "tap",
        help="print every message of a site as one JSON line",
        description=(
            "Subscribe (client mode) to a site's traffic on a Zenoh router and print each decoded\n"
            "message as one JSON line with its key and type. Undecodable payloads are printed as a\n"
            "JSON line with the codec's error and counted. A summary goes to stderr at the end."
        ),
        epilog=(
            "examples:\n"
            "  ecoramp bus tap --connect tcp/127.0.0.1:PORT\n"
            "  ecoramp bus tap --connect tcp/127.0.0.1:PORT --site sr91 --key 'ecoramp/sr91/v2x/bsm/*' --count 10\n"
            "PORT: the site router's port: `ecoramp run --strategy optimal_control` prints it at start on a\n"
            "      terminal, --opt router_listen=tcp/127.0.0.1:PORT fixes it, summary.json run.router keeps it;\n"
            "      or the RSU's --listen\n"
            "key scheme: ecoramp/<site>/{v2x/bsm/<vid>, v2x/cmd/<vid>, rsu/group, rsu/plan, sim/sense/<vid>,\n"
            "            sim/action/<vid>, clock/tick/<phase>, clock/ack/<sender>, alive/...}"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    tap.add_argument("--connect", required=True, action="append", metavar="ENDPOINT",
                     help="router endpoint, e.g. tcp/127.0.0.1:PORT (repeatable)")
    tap.add_argument("--site", default=keys.DEFAULT_SITE, help=f"site id (default {keys.DEFAULT_SITE})")
    tap.add_argument("--key", metavar="KEYEXPR", help="key expression to tap (default ecoramp/<site>/**)")
    tap.add_argument("--count", type=int, metavar="N", help="stop after N lines (messages and rejects)")
    tap.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    tap.add_argument("--alive", action="store_true", help="also print liveliness tokens (agents, RSU, harness)")
    tap.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config file (overrides the safe defaults)")
    tap.set_defaults(func=run)
    bus.set_defaults(func=lambda args: (bus.print_help(), 2)[1])


def _to_json(obj: Any) -> Any:
    """Builtins for json.dumps; non-finite floats become strings (valid messages have none)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return repr(obj)
    if isinstance(obj, dict):
        return {str(k): _to_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_json(v) for v in obj]
    return obj


def _line(key: str, payload: bytes, rx_wall: float, rejects: RejectCounter) -> dict[str, Any]:
    try:
        msg = decode(payload)
    except CodecError as exc:
        rejects.add(exc)
        return {"key": key, "rx_wall": rx_wall, "error": {"field": exc.field, "reason": exc.reason, "detail": exc.detail},
                "bytes": len(payload)}
    return {"key": key, "type": tag_of(msg), "rx_wall": rx_wall, "msg": msgspec.to_builtins(msg)}


def run(args: argparse.Namespace) -> int:
    import zenoh

    from messages.session import open_session  # zenoh is imported only when tapping

    keys.check_id(args.site, "--site")
    if args.count is not None and args.count < 1:
        raise UserError("--count", "an integer >= 1", args.count)
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UserError("--duration", "a number of seconds > 0", args.duration)
    key_expr = args.key or keys.site_all(args.site)
    inbox: queue.SimpleQueue[Any] = queue.SimpleQueue()
    rejects = RejectCounter()
    counts = {"messages": 0, "lines": 0}

    def on_sample(sample: Any) -> None:
        inbox.put(("data", str(sample.key_expr), sample.kind, sample.payload.to_bytes(), time.time()))

    def on_alive(sample: Any) -> None:
        inbox.put(("alive", str(sample.key_expr), sample.kind, b"", time.time()))

    old_term = signal.signal(signal.SIGTERM, lambda signum, frame: inbox.put(_STOP))
    deadline = None if args.duration is None else time.monotonic() + args.duration
    try:
        with open_session("client", connect=args.connect, config_file=args.zenoh_config) as session:
            subs = []  # keep references: dropping a subscriber undeclares it
            try:
                subs.append(session.declare_subscriber(key_expr, on_sample))
            except zenoh.ZError as exc:
                raise UserError("--key", "a valid Zenoh key expression", f"{key_expr}: {exc}".split(" at /")[0]) from None
            if args.alive:
                subs.append(session.liveliness().declare_subscriber(keys.all_alive(args.site), on_alive, history=True))
            _pump(inbox, args.count, deadline, rejects, counts)
    except KeyboardInterrupt:
        pass  # Ctrl-C is how a tap is stopped; the with-block has closed the session
    except BrokenPipeError:  # e.g. piped into `head`: stop quietly, no flush error at exit
        stdout_to_devnull()
    finally:
        signal.signal(signal.SIGTERM, old_term)
    summary = {"key": key_expr, "messages": counts["messages"], "rejected": rejects.as_dict()}
    print(json.dumps({"tap": summary}), file=sys.stderr)
    return 0


def _pump(inbox: queue.SimpleQueue[Any], count: int | None, deadline: float | None, rejects: RejectCounter,
          counts: dict[str, int]) -> None:
    """Print queued samples as JSON lines until --count, --duration or a stop request."""
    import zenoh

    out = sys.stdout
    while count is None or counts["lines"] < count:
        timeout = 0.2 if deadline is None else min(0.2, deadline - time.monotonic())
        if timeout <= 0:
            return
        try:
            item = inbox.get(timeout=timeout)
        except queue.Empty:
            continue
        if item is _STOP:
            return
        what, key, kind, payload, rx_wall = item
        if what == "alive":
            rec = {"key": key, "type": "alive", "rx_wall": rx_wall, "state": "up" if kind == zenoh.SampleKind.PUT else "down"}
        elif kind != zenoh.SampleKind.PUT:
            rejects.add("delete")
            rec = {"key": key, "rx_wall": rx_wall, "error": {"field": "$", "reason": "delete", "detail": "delete sample"},
                   "bytes": 0}
        else:
            rec = _line(key, payload, rx_wall, rejects)
            counts["messages"] += "error" not in rec
        out.write(json.dumps(_to_json(rec), separators=(",", ":"), allow_nan=False) + "\n")
        out.flush()
        counts["lines"] += 1
