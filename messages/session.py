"""The single place that builds Zenoh configurations and sessions (router, client, peer).

Safe defaults: multicast and gossip scouting off, `scouting/delay` 0 (peer/router open at once
instead of waiting ~500 ms), no listen endpoint for clients and peers, and for a router with no
listen endpoint `tcp/127.0.0.1:<free port>`. Loopback is only the default: endpoints given
explicitly are used as given.

Precedence, lowest to highest:
  1. the safe defaults above;
  2. a standard Zenoh JSON5 config file (`config_file`, loaded with `zenoh.Config.from_file`):
     every key it sets beats the defaults (a key counts as set when its value differs from
     Zenoh's built-in default);
  3. what the caller states explicitly: `mode` (the process's role), `connect` and `listen`
     (e.g. `--connect` on the command line), as zenohd does with its command-line flags.

Always close sessions (`open_session` / `Router` do): a process holding a subscriber on an
unclosed session never exits. Never fork after opening one; use subprocess or spawn.
"""

from __future__ import annotations

import json
import re
import socket
from contextlib import contextmanager
from types import TracebackType
from typing import Iterator, Sequence

import zenoh

from messages.errors import UserError

MODES = ("router", "client", "peer")
LOOPBACK = "127.0.0.1"
OPEN_RETRIES = 5  # router opens on a fresh free port when another process took the port first


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port that is free on `host` right now (the OS picks it; never Zenoh's fixed default port)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def loopback_endpoint(port: int) -> str:
    """`tcp/127.0.0.1:<port>`."""
    return f"tcp/{LOOPBACK}:{int(port)}"


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    # serde/json5 wrapper around the real message (which may hold escaped quotes), and its place
    inner = re.search(r'msg: "((?:[^"\\]|\\.)*)"(?:, location: Some\(Location \{ line: (\d+), column: (\d+))?', text)
    if inner:  # Rust's escapes: \n \t \r become spaces (one line), \" \\ the character
        msg = re.sub(r"\\(.)", lambda m: " " if m.group(1) in "ntr" else m.group(1), inner.group(1))
        msg = re.sub(r" at /\S+?\.rs:\d+\.?", "", msg)[:300]  # Zenoh's own source location
        return msg + (f" (line {inner.group(2)}, column {inner.group(3)})" if inner.group(2) else "")
    return text.split(" at /")[0][:300]  # drop the Rust source location


def _endpoints(field: str, value: object) -> list[str]:
    if isinstance(value, str) or not isinstance(value, Sequence) or not all(isinstance(e, str) and e for e in value):
        raise UserError(field, "a list of Zenoh endpoints like tcp/127.0.0.1:PORT", value)
    return list(value)


def zenoh_config(
    mode: str | None = "client",
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    config_file: str | None = None,
) -> zenoh.Config:
    """Build a `zenoh.Config` (precedence: safe defaults < `config_file` < explicit arguments).

    `mode=None` lets the file choose the mode (client if it does not). Bad values raise UserError.
    """
    if mode is not None and mode not in MODES:
        raise UserError("mode", "one of router, client, peer", mode)
    baseline = zenoh.Config()
    if config_file is not None:
        try:
            cfg = zenoh.Config.from_file(str(config_file))
        except zenoh.ZError as exc:
            raise UserError("zenoh_config", "a readable Zenoh JSON5 config file", f"{config_file}: {_one_line(exc)}") from None
    else:
        cfg = zenoh.Config()

    def file_sets(key: str) -> bool:
        return config_file is not None and cfg.get_json(key) != baseline.get_json(key)

    if mode is None:
        mode = json.loads(cfg.get_json("mode")) if file_sets("mode") else "client"
        if mode not in MODES:
            raise UserError("zenoh_config.mode", "one of router, client, peer", mode)
    cfg.insert_json5("mode", json.dumps(mode))

    defaults: dict[str, object] = {
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "connect/endpoints": [],
        "listen/endpoints": [loopback_endpoint(free_port())] if mode == "router" else [],
    }
    if mode in ("peer", "router"):
        defaults["scouting/delay"] = 0
    for key, value in defaults.items():
        if key == "listen/endpoints" and listen is not None:
            continue  # explicit below; do not burn a port
        if not file_sets(key):
            cfg.insert_json5(key, json.dumps(value))
    for field, value in (("connect", connect), ("listen", listen)):
        if value is not None:
            eps = _endpoints(field, value)
            try:
                cfg.insert_json5(f"{field}/endpoints", json.dumps(eps))
            except zenoh.ZError as exc:
                raise UserError(field, "Zenoh endpoints like tcp/127.0.0.1:PORT", f"{eps}: {_one_line(exc)}") from None
    return cfg


def unbindable(endpoint: str) -> str | None:
    """Why a router could not listen on a `tcp/HOST:PORT` (or `tls/...`) endpoint here (None: it
    can, now). A probe bind and close, so a bad endpoint fails before a run touches anything;
    other protocols are left to Zenoh. Endpoint metadata (`?...`) and config (`#...`) are ignored."""
    proto, _, addr = endpoint.partition("/")
    if proto not in ("tcp", "tls"):
        return None
    host, sep, port = addr.split("#")[0].split("?")[0].rpartition(":")
    host = host.strip("[]")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        return "the port must be a number in [0, 65535]"
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as a listening server does
            s.bind((host, int(port)))
    except OSError as exc:
        return exc.strerror or str(exc)
    return None


def configured_endpoints(cfg: zenoh.Config, field: str = "listen") -> list[str]:
    """The `listen` or `connect` endpoints a config will use for its mode."""
    value = json.loads(cfg.get_json(f"{field}/endpoints"))
    if isinstance(value, dict):  # per-mode form {"router": [...], "peer": [...]}
        value = value.get(json.loads(cfg.get_json("mode")) or "peer", [])
    return list(value)


def open_config(cfg: zenoh.Config) -> zenoh.Session:
    """`zenoh.open` with a one-line UserError when it fails (e.g. no router at the endpoint)."""
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        if json.loads(cfg.get_json("mode")) == "router":
            field, expected = "listen", "endpoints the router can bind"
        else:
            field, expected = "connect", "a reachable Zenoh endpoint"
        eps = configured_endpoints(cfg, field)
        raise UserError(field, expected, f"{', '.join(eps) or 'none'}: {_one_line(exc)}") from None


@contextmanager
def open_session(
    mode: str | None = "client",
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    config_file: str | None = None,
) -> Iterator[zenoh.Session]:
    """Open a Zenoh session (see `zenoh_config`) and always close it on exit."""
    session = open_config(zenoh_config(mode, connect, listen, config_file))
    try:
        yield session
    finally:
        session.close()


class Router:
    """An in-process Zenoh router (the harness hosts the site's); `endpoint` is what clients connect
    to. `session` is a full session: its owner may publish and subscribe on it (no loopback hop),
    and `close()` closes it.

    Without `listen` it binds `tcp/127.0.0.1:<free port>`, retrying on a new port if another
    process took that port first. Use as a context manager, or call `close()`.
    """

    def __init__(self, listen: Sequence[str] | None = None, config_file: str | None = None):
        self._listen = None if listen is None else _endpoints("listen", listen)
        self._config_file = config_file
        self.session: zenoh.Session | None = None
        self.endpoints: list[str] = []

    def open(self) -> Router:
        if self.session is not None:
            return self
        last: UserError | None = None
        for _ in range(OPEN_RETRIES if self._listen is None else 1):
            cfg = zenoh_config("router", None, self._listen, self._config_file)
            try:
                self.session = open_config(cfg)
            except UserError as exc:
                last = exc
                continue
            self.endpoints = configured_endpoints(cfg, "listen")
            return self
        assert last is not None
        raise last

    @property
    def endpoint(self) -> str:
        """The first listen endpoint, e.g. `tcp/127.0.0.1:40123`."""
        if not self.endpoints:
            raise RuntimeError("router is not open")
        return self.endpoints[0]

    def close(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None

    def __enter__(self) -> Router:
        return self.open()

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()
