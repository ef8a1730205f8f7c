"""Typed publish/subscribe over a Zenoh session, with the codec and the receiver-side impairment.

- `Publisher`: encode with the codec and put on one key (express, congestion control BLOCK so
  no message is silently dropped by a full queue); counts `sent` for impaired links.
- `PublisherPool`: one declared publisher per id (e.g. the RSU's command per vehicle).
- `Subscriber`: decode each sample on Zenoh's thread and call `handler(key, msg)`.
- `ImpairedSubscriber`: decode, then push into an `ImpairedInbox` (seeded drop/delay);
  the process takes due messages with `pop_due(now)` (`on_push` tells it one is held).

Callbacks never raise: undecodable payloads are counted in a `RejectCounter` by reason (plus
`key_mismatch` when a message's vid/sender/worker differs from its key's id, or a tick's phase from
its key's phase; `delete` for delete samples),
handler exceptions are counted and logged.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable, Generic, Literal, TypeVar

import zenoh

from messages import keys
from messages.clock import WallClock
from messages.codec import RejectCounter, decode, decode_as, encode, stream_meta
from messages.errors import CodecError
from messages.impairment import ImpairedInbox, LinkCounters, LinkModel

log = logging.getLogger(__name__)

M = TypeVar("M")

ARRIVED_KEEP = 64  # seqs remembered per stream for `wait_for` (a lockstep wait asks for the newest one)

_CONGESTION = {"block": zenoh.CongestionControl.BLOCK, "drop": zenoh.CongestionControl.DROP}


def _key_id(msg: Any) -> str | None:
    """The id a message claims, to compare with its key's id chunk."""
    for field in ("vid", "sender", "worker"):
        ident = getattr(msg, field, None)
        if ident is not None:
            return ident
    return None


class Publisher:
    """Publish messages of any type on one key: `put(msg)` encodes and sends (express by default)."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        *,
        express: bool = True,
        congestion: Literal["block", "drop"] = "block",
        counters: LinkCounters | None = None,
    ):
        self.key = key
        self.counters = counters
        self._pub = session.declare_publisher(key, express=express, congestion_control=_CONGESTION[congestion])

    def put(self, msg: Any) -> None:
        """Encode (CodecError if the message cannot go on the wire) and publish."""
        self._pub.put(encode(msg))
        if self.counters is not None:
            self.counters.add("sent")

    def put_bytes(self, data: bytes) -> None:
        """Publish a raw payload (tests and tools; bypasses the codec and the counters)."""
        self._pub.put(data)

    def matched(self) -> bool:
        """Whether a subscriber currently matches this key."""
        return bool(self._pub.matching_status.matching)

    def wait_matched(self, timeout: float = 5.0) -> bool:
        """Wait until some subscriber matches (False on timeout)."""
        end = time.monotonic() + timeout
        while not self.matched():
            if time.monotonic() > end:
                return False
            time.sleep(0.002)
        return True

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except zenoh.ZError:
            pass  # session already closed

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PublisherPool:
    """Lazily declared publishers keyed by id: `put(ident, msg)` publishes on `key_fn(ident)`."""

    def __init__(self, session: zenoh.Session, key_fn: Callable[[str], str], **kwargs: Any):
        self._session = session
        self._key_fn = key_fn
        self._kwargs = kwargs
        self._pubs: dict[str, Publisher] = {}

    def publisher(self, ident: str) -> Publisher:
        pub = self._pubs.get(ident)
        if pub is None:
            pub = self._pubs[ident] = Publisher(self._session, self._key_fn(ident), **self._kwargs)
        return pub

    def put(self, ident: str, msg: Any) -> None:
        self.publisher(ident).put(msg)

    def drop(self, ident: str) -> None:
        """Undeclare the publisher of an id that left (e.g. a vehicle that exited)."""
        pub = self._pubs.pop(ident, None)
        if pub is not None:
            pub.close()

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.close()
        self._pubs.clear()


class _Decoding:
    """Shared sample -> message step: decode, check the key, count rejects."""

    def __init__(self, expect: type | None, rejects: RejectCounter | None, check_key: bool):
        self.expect = expect
        self.rejects = rejects if rejects is not None else RejectCounter()
        self.check_key = check_key
        self.handler_errors = 0
        self._key_ids: dict[str, tuple[str | None, str | None]] = {}  # key -> (kind, id chunk), parsed once

    def decode(self, sample: zenoh.Sample) -> tuple[str, Any] | None:
        key = str(sample.key_expr)
        if sample.kind != zenoh.SampleKind.PUT:
            self.rejects.add("delete")
            return None
        try:
            data = sample.payload.to_bytes()
            msg = decode(data) if self.expect is None else decode_as(data, self.expect)
        except CodecError as exc:
            self.rejects.add(exc)
            return None
        if self.check_key:
            try:
                kind, kid = self._key_ids[key]
            except KeyError:
                try:
                    info = keys.parse(key)
                    kind, kid = info.kind, info.id
                except ValueError:
                    kind, kid = None, None
                if len(self._key_ids) > 65_536:
                    self._key_ids.clear()
                self._key_ids[key] = (kind, kid)
            # a tick's key names its phase; other keys name the sender (vid, sender or worker)
            claimed = getattr(msg, "phase", None) if kind == "tick" else _key_id(msg)
            if kid is not None and claimed is not None and kid != claimed:
                self.rejects.add("key_mismatch")
                return None
        return key, msg

    def handler_failed(self, exc: BaseException) -> None:
        self.handler_errors += 1
        if self.handler_errors <= 3 or self.handler_errors % 1000 == 0:
            log.error("message handler failed (%d so far): %r", self.handler_errors, exc, exc_info=exc)


class Subscriber(_Decoding):
    """Decode samples on `key_expr` and call `handler(key, msg)` on Zenoh's receive thread.

    `expect`: the only message type accepted (others count as `unexpected_type`), or None for any.
    `check_key`: reject a message whose vid/sender/worker (a tick: phase) differs from its key's id chunk.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        handler: Callable[[str, Any], None],
        *,
        expect: type | None = None,
        rejects: RejectCounter | None = None,
        check_key: bool = True,
    ):
        super().__init__(expect, rejects, check_key)
        self._handler = handler
        self._sub = session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            got = self.decode(sample)
            if got is not None:
                self._handler(*got)
        except BaseException as exc:  # noqa: BLE001 -- never raise into Zenoh's thread
            self.handler_failed(exc)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except zenoh.ZError:
            pass


class ImpairedSubscriber(_Decoding, Generic[M]):
    """Receive V2X messages (`Bsm` uplink or `AccelCommand` downlink) through a seeded link model.

    Each decoded message counts as received, then the model drops it or holds it until due:
    clock "sim" (lockstep): due = the message's sim send time + delay, deadline = valid_until;
    clock "wall" (realtime): due = receipt + delay on `wall` (the run's wall-paced sim clock, so the
    delay and the validity stay sim seconds at any speed factor), deadline shifted alike.
    `pop_due(now)` returns due messages in (due, stream, seq) order; `wait_for(expect)` blocks
    until the given seqs have physically arrived (lockstep's Tick.expect / Sense.expect_cmd_seq).
    `keep_dropped`: `inbox.pop_dropped()` returns the messages the model dropped (for a recorder).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        model: LinkModel | None,
        *,
        expect: type[M],
        clock: Literal["sim", "wall"] = "sim",
        wall: WallClock | None = None,
        rejects: RejectCounter | None = None,
        counters: LinkCounters | None = None,
        check_key: bool = True,
        on_push: Callable[[], None] | None = None,
        keep_dropped: bool = False,
    ):
        if clock not in ("sim", "wall"):
            raise ValueError(f"clock must be 'sim' or 'wall', got {clock!r}")
        if clock == "wall" and wall is None:
            raise ValueError("clock 'wall' needs the run's WallClock (`wall`)")
        super().__init__(expect, rejects, check_key)
        self.clock = clock
        self.wall = wall
        self.inbox: ImpairedInbox[M] = ImpairedInbox(model, counters, keep_dropped)
        # stream -> the last ARRIVED_KEEP seqs received (insertion-ordered): `wait_for` asks for the
        # seq itself, so one forged huge seq cannot make every later wait return at once
        self._arrived: dict[str, dict[int, None]] = {}
        self._cond = threading.Condition()
        self._on_push = on_push
        self._sub = session.declare_subscriber(key_expr, self._on_sample)

    @property
    def counters(self) -> LinkCounters:
        return self.inbox.counters

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            got = self.decode(sample)
            if got is None:
                return
            msg = got[1]
            stream, seq, sent, deadline = stream_meta(msg)
            if self.clock == "wall":
                now = self.wall.now()
                deadline = None if deadline is None else now + (deadline - sent)
                sent = now
            held = self.inbox.push(msg, stream, seq, sent, deadline)
            with self._cond:
                got = self._arrived.setdefault(stream, {})
                got[seq] = None
                if len(got) > ARRIVED_KEEP:
                    del got[next(iter(got))]
                self._cond.notify_all()
            if held and self._on_push is not None:
                self._on_push()
        except BaseException as exc:  # noqa: BLE001 -- never raise into Zenoh's thread
            self.handler_failed(exc)

    def pop_due(self, now: float | None = None) -> list[M]:
        """Messages due at `now` (sim s; for clock "wall" the default is the wall clock's now)."""
        if now is None:
            if self.clock == "sim":
                raise ValueError("pop_due needs `now` (sim time) with clock 'sim'")
            now = self.wall.now()
        return self.inbox.pop_due(now)

    def received_seq(self, stream: str) -> int:
        """Highest of the last ARRIVED_KEEP seqs physically received from `stream` (-1 = none)."""
        with self._cond:
            return max(self._arrived.get(stream, ()), default=-1)

    def arrived(self, stream: str, seq: int) -> bool:
        """Whether message `seq` of `stream` has physically arrived (dropped by the model or not)."""
        with self._cond:
            return seq in self._arrived.get(stream, ())

    def wait_for(self, expect: dict[str, int], timeout: float) -> bool:
        """Block until every stream's seq in `expect` has arrived (dropped or not); False on timeout."""
        end = time.monotonic() + timeout
        with self._cond:
            while True:
                if all(q in self._arrived.get(s, ()) for s, q in expect.items()):
                    return True
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except zenoh.ZError:
            pass
