"""Seeded link impairment at the application layer (TCP would turn link loss into delay).

A message always crosses Zenoh; the RECEIVER's link model then decides its fate: dropped, or
held in a delay queue until the receiver's clock reaches `sent_time + delay` (lockstep: the
simulation clock and the sender's sim time; realtime: the wall clock, measured from receipt).
Uplink (BSM) and downlink (command) links are configured separately (`ImpairmentSpec`).

Delay models (`LinkSpec.jitter_dist`), with L = latency_s and J = jitter_s:

| jitter_dist   | delay distribution                                 | mean              |
|---------------|----------------------------------------------------|-------------------|
| "normal"      | N(L, J^2) truncated to [0, inf) (conditioned, not clipped) | ~L when L >> J |
| "uniform"     | U(L - J, L + J); requires J <= L                   | L                 |
| "exponential" | L + Exp(mean J): L is the floor, J the mean queueing | L + J           |

Loss models (`LinkSpec.loss`), with mean loss rate R = loss_rate and mean burst B = burst_len:
- "none";
- "bernoulli": each message lost independently with probability R;
- "gilbert_elliott": the simple Gilbert-Elliott chain (loss probability 1 in Bad, 0 in Good),
  p(Bad->Good) = 1/B, p(Good->Bad) = p(Bad->Good) / (1/R - 1), so the stationary loss rate is R
  and bursts are geometric with mean B. Needs p(Good->Bad) <= 1, i.e. R <= B / (B + 1).

Determinism: every draw is a pure function of (run seed, link name, stream, seq, purpose):
a SplitMix64 stream per (seed, link, stream, purpose), indexed by seq. The stream is the
sender's vid for BSMs and the target vid for commands (each vehicle has its own radio link). So a
message gets the same fate whatever the arrival order or process. The Gilbert-Elliott state
advances one transition per seq (gaps in seq advance the chain); the chain restarts from its
stationary distribution every 65536 seqs, so computing any state costs at most that many steps.
"""

from __future__ import annotations

import hashlib
import heapq
import itertools
import math
import threading
from dataclasses import asdict, dataclass, field
from statistics import NormalDist
from typing import Any, Generic, Mapping, TypeVar

from messages.errors import UserError

JITTER_DISTS = ("normal", "uniform", "exponential")
LOSS_MODELS = ("none", "bernoulli", "gilbert_elliott")
DELAY_MAX = 60.0  # s, bound on latency_s and jitter_s
DEADLINE_TOL_S = 1e-6  # s; arriving at the deadline (to float noise) is on time: the agent's own freshness test
BURST_MAX = 1.0e6  # messages, bound on burst_len
GE_EPOCH = 65_536  # seqs between stationary restarts of the Gilbert-Elliott chain
GE_CHECKPOINT = 256  # seqs between cached chain states (random access cost <= this many steps)

_MASK64 = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15  # SplitMix64 increment
_U53 = 2.0**-53
_P_MAX = math.nextafter(1.0, 0.0)
_STD_NORMAL = NormalDist()

_LINK_FIELDS = ("latency_s", "jitter_s", "jitter_dist", "loss", "loss_rate", "burst_len")


def _number(prefix: str, name: str, value: Any, lo: float, hi: float, hi_open: bool = False) -> float:
    interval = f"[{lo:g}, {hi:g}{')' if hi_open else ']'}"
    ok = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
    if ok:
        ok = lo <= value < hi if hi_open else lo <= value <= hi
    if not ok:
        raise UserError(f"{prefix}.{name}", f"a number in {interval}", value)
    return float(value)


def _choice(prefix: str, name: str, value: Any, allowed: tuple[str, ...]) -> str:
    if value not in allowed or not isinstance(value, str):
        raise UserError(f"{prefix}.{name}", "one of " + ", ".join(repr(a) for a in allowed), value)
    return value


@dataclass(frozen=True)
class LinkSpec:
    """One direction's impairment: delay = latency_s + jitter (jitter_dist), loss model.

    latency_s, jitter_s in [0, 60] s; loss_rate in [0, 1) (0 unless loss is set); burst_len >= 1
    messages (only for "gilbert_elliott"). Invalid values raise a one-line UserError.
    """

    latency_s: float = 0.0
    jitter_s: float = 0.0
    jitter_dist: str = "normal"
    loss: str = "none"
    loss_rate: float = 0.0
    burst_len: float = 1.0

    def __post_init__(self) -> None:
        for name, value in _validate_link(self.__dict__, "link").items():
            object.__setattr__(self, name, value)  # ints -> floats

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None, prefix: str = "link") -> LinkSpec:
        """Build from a mapping (e.g. a TOML table); errors name `<prefix>.<field>`."""
        if d is None:
            return cls()
        if not isinstance(d, Mapping):
            raise UserError(prefix, "a table with keys " + ", ".join(_LINK_FIELDS), type(d).__name__)
        for key in d:
            if key not in _LINK_FIELDS:
                raise UserError(f"{prefix}.{key}", "a known key (" + ", ".join(_LINK_FIELDS) + ")")
        values = {**asdict(cls()), **d}
        return cls(**_validate_link(values, prefix))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def ideal(self) -> bool:
        """No delay and no loss."""
        return self.latency_s == 0.0 and self.jitter_s == 0.0 and self.loss == "none"

    @property
    def ge_p_bg(self) -> float:
        """Gilbert-Elliott p(Bad -> Good) = 1 / burst_len."""
        return 1.0 / self.burst_len

    @property
    def ge_p_gb(self) -> float:
        """Gilbert-Elliott p(Good -> Bad) = p(Bad -> Good) / (1/loss_rate - 1)."""
        r = self.loss_rate
        return 0.0 if r == 0.0 else self.ge_p_bg * r / (1.0 - r)


def _validate_link(v: Mapping[str, Any], prefix: str) -> dict[str, Any]:
    out = {
        "latency_s": _number(prefix, "latency_s", v["latency_s"], 0.0, DELAY_MAX),
        "jitter_s": _number(prefix, "jitter_s", v["jitter_s"], 0.0, DELAY_MAX),
        "jitter_dist": _choice(prefix, "jitter_dist", v["jitter_dist"], JITTER_DISTS),
        "loss": _choice(prefix, "loss", v["loss"], LOSS_MODELS),
        "loss_rate": _number(prefix, "loss_rate", v["loss_rate"], 0.0, 1.0, hi_open=True),
        "burst_len": _number(prefix, "burst_len", v["burst_len"], 1.0, BURST_MAX),
    }
    if out["jitter_dist"] == "uniform" and out["jitter_s"] > out["latency_s"]:
        raise UserError(
            f"{prefix}.jitter_s", f"<= latency_s ({out['latency_s']:g}) for uniform jitter (delay = latency_s +- jitter_s)", v["jitter_s"]
        )
    if out["loss"] == "none" and out["loss_rate"] != 0.0:
        raise UserError(f"{prefix}.loss_rate", "0 when loss is 'none' (set loss to 'bernoulli' or 'gilbert_elliott')", v["loss_rate"])
    if out["loss"] != "gilbert_elliott" and out["burst_len"] != 1.0:
        raise UserError(f"{prefix}.burst_len", "1 unless loss is 'gilbert_elliott'", v["burst_len"])
    if out["loss"] == "gilbert_elliott":
        b, r = out["burst_len"], out["loss_rate"]
        if r > b / (b + 1.0):
            raise UserError(
                f"{prefix}.loss_rate",
                f"<= burst_len/(burst_len+1) = {b / (b + 1.0):.4g} for Gilbert-Elliott with burst_len {b:g}",
                v["loss_rate"],
            )
    return out


@dataclass(frozen=True)
class ImpairmentSpec:
    """Uplink (vehicle -> RSU, BSMs) and downlink (RSU -> vehicle, commands) link specs."""

    uplink: LinkSpec = field(default_factory=LinkSpec)
    downlink: LinkSpec = field(default_factory=LinkSpec)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None, prefix: str = "impairment") -> ImpairmentSpec:
        """Build from {"uplink": {...}, "downlink": {...}} (either may be absent = ideal)."""
        if d is None:
            return cls()
        if not isinstance(d, Mapping):
            raise UserError(prefix, "a table with keys uplink, downlink", type(d).__name__)
        for key in d:
            if key not in ("uplink", "downlink"):
                raise UserError(f"{prefix}.{key}", "a known key (uplink, downlink)")
        return cls(
            uplink=LinkSpec.from_dict(d.get("uplink"), f"{prefix}.uplink"),
            downlink=LinkSpec.from_dict(d.get("downlink"), f"{prefix}.downlink"),
        )

    def to_dict(self) -> dict[str, Any]:
        return {"uplink": self.uplink.to_dict(), "downlink": self.downlink.to_dict()}


# ---- seeded draws ---------------------------------------------------------------------------------


def stream_key(seed: int, link: str, stream: str, purpose: str) -> int:
    """64-bit key of one draw stream; distinct (seed, link, stream, purpose) give independent streams."""
    text = f"{int(seed)}\x1f{link}\x1f{stream}\x1f{purpose}".encode()
    return int.from_bytes(hashlib.blake2b(text, digest_size=8, person=b"ecoramp-impair").digest(), "big")


def uniform(key: int, seq: int) -> float:
    """The seq-th output of the SplitMix64 stream `key`, as a float in the open interval (0, 1)."""
    z = (key + (seq + 1) * _GOLDEN) & _MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    z ^= z >> 31
    return ((z >> 11) + 0.5) * _U53


class _GeChain:
    """Gilbert-Elliott state per seq for one stream, computed lazily with a cursor and checkpoints."""

    __slots__ = ("key", "p_gb", "p_bg", "rate", "cur_seq", "cur_bad", "checkpoints")

    def __init__(self, key: int, p_gb: float, p_bg: float, rate: float):
        self.key, self.p_gb, self.p_bg, self.rate = key, p_gb, p_bg, rate
        self.cur_seq = -1
        self.cur_bad = False
        self.checkpoints: dict[int, bool] = {}

    def bad(self, seq: int) -> bool:
        start = seq - seq % GE_EPOCH
        if start <= self.cur_seq <= seq:
            k, bad = self.cur_seq, self.cur_bad
        else:
            k = seq - seq % GE_CHECKPOINT
            while k > start and k not in self.checkpoints:
                k -= GE_CHECKPOINT
            if k in self.checkpoints:
                bad = self.checkpoints[k]
            else:  # epoch start: stationary draw
                k, bad = start, uniform(self.key, start) < self.rate
                self.checkpoints[k] = bad
        key, p_gb, p_bg, cps = self.key, self.p_gb, self.p_bg, self.checkpoints
        for j in range(k + 1, seq + 1):
            u = uniform(key, j)
            bad = u >= p_bg if bad else u < p_gb
            if j % GE_CHECKPOINT == 0:
                cps[j] = bad
        self.cur_seq, self.cur_bad = seq, bad
        return bad


class LinkModel:
    """The seeded fate of each message on one link: `lost(stream, seq)`, `delay(stream, seq)`."""

    def __init__(self, spec: LinkSpec, seed: int, name: str):
        self.spec = spec
        self.seed = int(seed)
        self.name = name
        self._keys: dict[tuple[str, str], int] = {}
        self._chains: dict[str, _GeChain] = {}
        self._lock = threading.Lock()
        s = spec
        if s.jitter_dist == "normal" and s.jitter_s > 0.0:
            self._phi_a = _STD_NORMAL.cdf(-s.latency_s / s.jitter_s)  # P(N(L, J^2) < 0)

    def _key(self, stream: str, purpose: str) -> int:
        k = self._keys.get((stream, purpose))
        if k is None:
            k = self._keys[(stream, purpose)] = stream_key(self.seed, self.name, stream, purpose)
        return k

    def lost(self, stream: str, seq: int) -> bool:
        """Whether message `seq` of `stream` is lost on this link."""
        if type(seq) is not int or seq < 0:
            raise ValueError(f"seq must be an int >= 0, got {seq!r}")
        s = self.spec
        if s.loss == "none":
            return False
        if s.loss == "bernoulli":
            return uniform(self._key(stream, "loss"), seq) < s.loss_rate
        with self._lock:
            chain = self._chains.get(stream)
            if chain is None:
                chain = self._chains[stream] = _GeChain(self._key(stream, "ge"), s.ge_p_gb, s.ge_p_bg, s.loss_rate)
            return chain.bad(seq)

    def delay(self, stream: str, seq: int) -> float:
        """Delay (s) of message `seq` of `stream` on this link (see the module table)."""
        s = self.spec
        lat, jit = s.latency_s, s.jitter_s
        if jit == 0.0:
            return lat
        u = uniform(self._key(stream, "delay"), seq)
        if s.jitter_dist == "normal":  # inverse CDF of the normal conditioned on >= 0
            p = min(self._phi_a + u * (1.0 - self._phi_a), _P_MAX)
            return max(lat + jit * _STD_NORMAL.inv_cdf(p), 0.0)
        if s.jitter_dist == "uniform":
            return lat + jit * (2.0 * u - 1.0)
        return lat - jit * math.log(u)  # exponential

    def fate(self, stream: str, seq: int) -> float | None:
        """The delay (s) of the message, or None if it is lost."""
        return None if self.lost(stream, seq) else self.delay(stream, seq)


# ---- counters and the receiver's delay queue -------------------------------------------------------


class LinkCounters:
    """Thread-safe message counters of one link end: sent (at the sender); received, dropped,
    delivered, late (delivered after its deadline) at the receiver."""

    FIELDS = ("sent", "received", "dropped", "delivered", "late")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._c = dict.fromkeys(self.FIELDS, 0)

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._c[name] += n

    def __getattr__(self, name: str) -> int:
        if name in LinkCounters.FIELDS:
            with self._lock:
                return self._c[name]
        raise AttributeError(name)

    def as_dict(self) -> dict[str, int]:
        """The counters plus pending = received - dropped - delivered (still in the delay queue)."""
        with self._lock:
            d = dict(self._c)
        d["pending"] = d["received"] - d["dropped"] - d["delivered"]
        return d


T = TypeVar("T")


class DelayQueue(Generic[T]):
    """Messages held until due; `pop_due(now)` returns them ordered by (due, stream, seq). Thread-safe."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, str, int, int, float | None, T]] = []
        self._tie = itertools.count()
        self._lock = threading.Lock()

    def push(self, msg: T, due: float, stream: str, seq: int, deadline: float | None = None) -> None:
        with self._lock:
            heapq.heappush(self._heap, (due, stream, seq, next(self._tie), deadline, msg))

    def pop_due_entries(self, now: float) -> list[tuple[float, str, int, float | None, T]]:
        """(due, stream, seq, deadline, msg) of every message with due <= now, in order."""
        out = []
        with self._lock:
            heap = self._heap
            while heap and heap[0][0] <= now:
                due, stream, seq, _, deadline, msg = heapq.heappop(heap)
                out.append((due, stream, seq, deadline, msg))
        return out

    def next_due(self) -> float | None:
        with self._lock:
            return self._heap[0][0] if self._heap else None

    def __len__(self) -> int:
        with self._lock:
            return len(self._heap)


class ImpairedInbox(Generic[T]):
    """Receiver side of a link: `push` draws the message's fate (drop or delay), `pop_due(now)`
    hands out the messages whose `sent_time + delay <= now`, ordered by (due, stream, seq).

    `now` and `sent_time` must be on one clock: sim time in lockstep, or a monotonic wall clock
    with `sent_time` = receipt time in realtime. A message popped after its `deadline` counts as late.
    `keep_dropped`: also keep each dropped message until `pop_dropped` (a recorder logs its fate).
    """

    def __init__(self, model: LinkModel | None = None, counters: LinkCounters | None = None,
                 keep_dropped: bool = False):
        self.model = model
        self.counters = counters if counters is not None else LinkCounters()
        self._queue: DelayQueue[T] = DelayQueue()
        self._keep_dropped = keep_dropped
        self._dropped: list[T] = []
        self._dropped_lock = threading.Lock()

    def push(self, msg: T, stream: str, seq: int, sent_time: float, deadline: float | None = None) -> bool:
        """Receive one message; returns False if the link model drops it."""
        self.counters.add("received")
        delay = 0.0 if self.model is None else self.model.fate(stream, seq)
        if delay is None:
            self.counters.add("dropped")
            if self._keep_dropped:
                with self._dropped_lock:
                    self._dropped.append(msg)
            return False
        self._queue.push(msg, sent_time + delay, stream, seq, deadline)
        return True

    def pop_dropped(self) -> list[T]:
        """The messages dropped since the last call, in arrival order (empty unless `keep_dropped`)."""
        with self._dropped_lock:
            out, self._dropped = self._dropped, []
        return out

    def pop_due(self, now: float) -> list[T]:
        """Every held message that is due at `now`, in (due, stream, seq) order."""
        entries = self._queue.pop_due_entries(now)
        if entries:
            late = sum(1 for e in entries if e[3] is not None and now > e[3] + DEADLINE_TOL_S)
            self.counters.add("delivered", len(entries))
            if late:
                self.counters.add("late", late)
        return [e[4] for e in entries]

    def next_due(self) -> float | None:
        """Due time of the earliest held message (None if empty)."""
        return self._queue.next_due()

    def __len__(self) -> int:
        return len(self._queue)


def link_models(spec: ImpairmentSpec, seed: int) -> tuple[LinkModel, LinkModel]:
    """(uplink, downlink) models of a run; link names "uplink" and "downlink" enter the draws."""
    return LinkModel(spec.uplink, seed, "uplink"), LinkModel(spec.downlink, seed, "downlink")
