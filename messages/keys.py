"""The one module that owns the Zenoh key-expression scheme.

Root `ecoramp/<site>`; one chunk per plane, then the kind, then the id where there is one:

| key expression                          | payload          | publisher -> subscriber     |
|-----------------------------------------|------------------|-----------------------------|
| `ecoramp/<site>/v2x/bsm/<vid>`          | `Bsm`            | agent -> RSU (uplink)       |
| `ecoramp/<site>/v2x/cmd/<vid>`          | `AccelCommand`   | RSU -> agent (downlink)     |
| `ecoramp/<site>/rsu/group`              | `GroupAnnounce`  | RSU -> all                  |
| `ecoramp/<site>/rsu/plan`               | `PlanAnnounce`   | RSU -> all                  |
| `ecoramp/<site>/sim/sense/<vid>`        | `Sense`          | harness -> agent            |
| `ecoramp/<site>/sim/action/<vid>`       | `Action`         | agent -> harness            |
| `ecoramp/<site>/sim/senses/<worker>`    | `SenseBatch`     | harness -> pool worker      |
| `ecoramp/<site>/sim/actions/<worker>`   | `ActionBatch`    | pool worker -> harness      |
| `ecoramp/<site>/clock/tick/<phase>`     | `Tick`           | harness -> RSU (decide); RSU -> agents, harness (act) |
| `ecoramp/<site>/clock/ack/<sender>`     | `Ack` (`AckBatch`) | any -> harness            |
| `ecoramp/<site>/alive/agent/<vid>`      | liveliness token | agent                       |
| `ecoramp/<site>/alive/rsu`              | liveliness token | RSU                         |
| `ecoramp/<site>/alive/harness`          | liveliness token | harness                     |

Pooled placement batches the simulator's plumbing per pool worker (`sim/senses`, `sim/actions`,
and in lockstep an `AckBatch` on the worker's ack key); V2X stays one key per vehicle.
One key per vehicle lets a router's access-control rules confine a vehicle to its own keys.
The clock has one key per phase so that each process receives only the ticks it acts on (the RSU
decide, the agents act): a tick carries one `expect` entry per vehicle, and every agent decoding
every tick cost each agent process a wake-up and a ~100-entry decode per phase for nothing.
Sites and ids are single chunks: 1..64 characters without `* $ # ? /`, whitespace or control
characters, and not starting with `@` (`schema.ID_PATTERN`).
"""

from __future__ import annotations

import re
from typing import NamedTuple, get_args

from messages.errors import UserError
from messages.schema import ID_PATTERN, ID_TEXT, TAGS, Message, Phase

ROOT = "ecoramp"
PHASES: tuple[str, ...] = get_args(Phase)  # the lockstep phases (`Tick.phase`), one clock key each
DEFAULT_SITE = "sr91"  # SR-91 E at Serfas Club Dr, the paper's test site

_ID = re.compile(ID_PATTERN)

# kind -> (path under the site root, has an id chunk, payload type or None for liveliness)
_SCHEME: dict[str, tuple[str, bool, type | None]] = {
    "bsm": ("v2x/bsm", True, TAGS["bsm"]),
    "cmd": ("v2x/cmd", True, TAGS["cmd"]),
    "group": ("rsu/group", False, TAGS["group"]),
    "plan": ("rsu/plan", False, TAGS["plan"]),
    "sense": ("sim/sense", True, TAGS["sense"]),
    "action": ("sim/action", True, TAGS["action"]),
    "senses": ("sim/senses", True, TAGS["senses"]),
    "actions": ("sim/actions", True, TAGS["actions"]),
    "tick": ("clock/tick", True, TAGS["tick"]),
    "ack": ("clock/ack", True, TAGS["ack"]),
    "alive_agent": ("alive/agent", True, None),
    "alive_rsu": ("alive/rsu", False, None),
    "alive_harness": ("alive/harness", False, None),
}
KINDS = tuple(_SCHEME)


class KeyInfo(NamedTuple):
    """A parsed key: its kind (e.g. "bsm"), site, and id (None for keys without one)."""

    kind: str
    site: str
    id: str | None


def check_id(value: object, field: str = "vid") -> str:
    """Return `value` if it is a valid site/vehicle/sender id chunk, else raise UserError."""
    if not isinstance(value, str) or _ID.search(value) is None or len(value) > 64:
        raise UserError(field, ID_TEXT, value)
    return value


def _key(kind: str, site: str, ident: str | None = None) -> str:
    path, has_id, _ = _SCHEME[kind]
    check_id(site, "site")
    if not has_id:
        return f"{ROOT}/{site}/{path}"
    if kind == "tick":
        if ident not in PHASES:
            raise UserError("phase", f"one of {', '.join(PHASES)}", ident)
        return f"{ROOT}/{site}/{path}/{ident}"
    field = {"ack": "sender", "senses": "worker", "actions": "worker"}.get(kind, "vid")
    return f"{ROOT}/{site}/{path}/{check_id(ident, field)}"


def bsm(site: str, vid: str) -> str:
    """`ecoramp/<site>/v2x/bsm/<vid>`: BSMs of one vehicle."""
    return _key("bsm", site, vid)


def cmd(site: str, vid: str) -> str:
    """`ecoramp/<site>/v2x/cmd/<vid>`: acceleration commands to one vehicle."""
    return _key("cmd", site, vid)


def sense(site: str, vid: str) -> str:
    """`ecoramp/<site>/sim/sense/<vid>`: onboard sensing of one vehicle."""
    return _key("sense", site, vid)


def action(site: str, vid: str) -> str:
    """`ecoramp/<site>/sim/action/<vid>`: the action one agent applies."""
    return _key("action", site, vid)


def senses(site: str, worker: str) -> str:
    """`ecoramp/<site>/sim/senses/<worker>`: the sensing batch of one pool worker's agents."""
    return _key("senses", site, worker)


def actions(site: str, worker: str) -> str:
    """`ecoramp/<site>/sim/actions/<worker>`: the action batch of one pool worker's agents."""
    return _key("actions", site, worker)


def tick(site: str, phase: str) -> str:
    """`ecoramp/<site>/clock/tick/<phase>`: the lockstep clock's ticks of one phase."""
    return _key("tick", site, phase)


def ack(site: str, sender: str) -> str:
    """`ecoramp/<site>/clock/ack/<sender>`: phase acknowledgements of one process."""
    return _key("ack", site, sender)


def group(site: str) -> str:
    """`ecoramp/<site>/rsu/group`: group announcements."""
    return _key("group", site)


def plan(site: str) -> str:
    """`ecoramp/<site>/rsu/plan`: plan announcements."""
    return _key("plan", site)


def alive_agent(site: str, vid: str) -> str:
    """`ecoramp/<site>/alive/agent/<vid>`: liveliness token of one vehicle agent."""
    return _key("alive_agent", site, vid)


def alive_rsu(site: str) -> str:
    """`ecoramp/<site>/alive/rsu`: liveliness token of the RSU."""
    return _key("alive_rsu", site)


def alive_harness(site: str) -> str:
    """`ecoramp/<site>/alive/harness`: liveliness token of the simulation harness."""
    return _key("alive_harness", site)


def _all(kind: str, site: str) -> str:
    return f"{ROOT}/{check_id(site, 'site')}/{_SCHEME[kind][0]}/*"


def all_bsm(site: str) -> str:
    """`ecoramp/<site>/v2x/bsm/*`."""
    return _all("bsm", site)


def all_cmd(site: str) -> str:
    """`ecoramp/<site>/v2x/cmd/*`."""
    return _all("cmd", site)


def all_sense(site: str) -> str:
    """`ecoramp/<site>/sim/sense/*`."""
    return _all("sense", site)


def all_action(site: str) -> str:
    """`ecoramp/<site>/sim/action/*`."""
    return _all("action", site)


def all_actions(site: str) -> str:
    """`ecoramp/<site>/sim/actions/*`."""
    return _all("actions", site)


def all_tick(site: str) -> str:
    """`ecoramp/<site>/clock/tick/*`: the ticks of every phase."""
    return _all("tick", site)


def all_ack(site: str) -> str:
    """`ecoramp/<site>/clock/ack/*`."""
    return _all("ack", site)


def all_alive_agents(site: str) -> str:
    """`ecoramp/<site>/alive/agent/*`."""
    return _all("alive_agent", site)


def all_alive(site: str) -> str:
    """`ecoramp/<site>/alive/**`: every liveliness token of the site."""
    return f"{ROOT}/{check_id(site, 'site')}/alive/**"


def all_v2x(site: str) -> str:
    """`ecoramp/<site>/v2x/**`: BSMs and commands."""
    return f"{ROOT}/{check_id(site, 'site')}/v2x/**"


def site_all(site: str) -> str:
    """`ecoramp/<site>/**`: everything published at a site."""
    return f"{ROOT}/{check_id(site, 'site')}/**"


_BY_PATH = {path: kind for kind, (path, _, _) in _SCHEME.items()}


def parse(key: str) -> KeyInfo:
    """Split a concrete key into (kind, site, id); raise ValueError if it is not in the scheme."""
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != ROOT:
        raise ValueError(f"not an {ROOT} key: {key!r}")
    site = parts[1]
    if _ID.search(site) is None:
        raise ValueError(f"bad site chunk in key {key!r}")
    kind = _BY_PATH.get("/".join(parts[2:4]))  # every plane/kind path is two chunks
    if kind is not None:
        rest = parts[4:]
        if _SCHEME[kind][1]:
            if kind == "tick" and not (len(rest) == 1 and rest[0] in PHASES):
                raise ValueError(f"key {key!r}: expected a phase ({', '.join(PHASES)}) after clock/tick")
            if len(rest) == 1 and _ID.search(rest[0]) and len(rest[0]) <= 64:
                return KeyInfo(kind, site, rest[0])
        elif not rest:
            return KeyInfo(kind, site, None)
    raise ValueError(f"key {key!r} is not in the {ROOT} scheme")


def payload_type(kind: str) -> type[Message] | None:
    """The message type carried on keys of `kind` (None for liveliness kinds)."""
    return _SCHEME[kind][2]
