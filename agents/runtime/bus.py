"""The CANS bus: key expressions, one :class:`Bus` interface, an in-process and a Zenoh implementation.

Every agent talks to the others through a :class:`Bus`. Two implementations share one contract:

* :class:`InProcessBus` -- one process, one thread, deterministic. Used by the ``lockstep`` runtime
  and by tests: the same sequence of calls gives the same sequence of deliveries, every time.
* :class:`ZenohBus` -- eclipse-zenoh 1.x sessions (publish/subscribe, queryable/get, liveliness),
  used by the ``realtime`` runtime where each agent is its own process, possibly on other hosts.

Key expressions are ``cans/<robot>/<topic>`` (see :class:`Topic`) and liveliness tokens
``cans/<robot>/alive/<agent>``; they are built by :func:`key_expr`, :func:`key_pattern` and
:func:`liveliness_key` only. Payloads are messages of :mod:`cans.agents.runtime.messages`, encoded on
:meth:`Bus.publish` and decoded before any callback runs. A payload that fails to decode (or is
larger than ``bus.max_message_bytes``) is counted per key expression and kind of error
(:meth:`Bus.drop_counts`), logged once per kind, and dropped: a callback never sees garbage and
the bus never raises into Zenoh's threads.

A consumer slower than its producer keeps only the newest message with :class:`LatestValue`
(:meth:`Bus.latest`), the thesis's "taking the last produced set of data", and counts the messages
it overwrote before they were taken.

Key-expression syntax and semantics follow the Zenoh key-expression specification
(https://github.com/eclipse-zenoh/roadmap/blob/main/rfcs/ALL/Key%20Expressions.md): ``/``
separates chunks, ``*`` matches exactly one chunk, ``**`` matches any number of chunks (also none).
"""

from __future__ import annotations

import enum
import functools
import importlib
import json
import logging
import re
import threading
from abc import ABC, abstractmethod
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

from cans.config.bus import BusConfig
from cans.config.errors import CansError, ConfigError, InputError

__all__ = [
    "KEY_PREFIX",
    "SHARED_MEMORY_DEFAULT",
    "Bus",
    "BusError",
    "Codec",
    "InProcessBus",
    "LatestValue",
    "LivelinessCallback",
    "MessageCallback",
    "QueryHandler",
    "Reply",
    "Subscription",
    "Topic",
    "ZenohBus",
    "health_topic",
    "key_expr",
    "key_intersects",
    "key_pattern",
    "liveliness_key",
    "liveliness_pattern",
    "split_key",
    "zenoh_config",
]

_log = logging.getLogger(__name__)

#: First chunk of every CANS key expression.
KEY_PREFIX = "cans"
#: Chunk between the robot name and the agent name in liveliness tokens.
_ALIVE = "alive"

_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


class BusError(CansError):
    """The bus cannot do what was asked: a closed session, an unreachable endpoint, ..."""


class Topic(enum.StrEnum):
    """The topics of CANS (the part of a key expression after ``cans/<robot>/``).

    Health topics are per agent: :func:`health_topic`.
    """

    RGBD = "sensor/rgbd"
    IMU = "sensor/imu"
    FEATURES = "imaging/features"
    MATCHES = "match/matches"
    STATE = "slam/state"
    CORRECTION = "slam/correction"
    BUFFER = "kvdb/buffer"
    QUERY = "kvdb/query"
    GOAL = "planning/goal"
    TRAJECTORY = "planning/trajectory"
    MISSION_STATUS = "mission/status"


#: First chunk of the health topics, ``health/<agent>``.
HEALTH = "health"


# --------------------------------------------------------------------------------------------
# Key expressions
# --------------------------------------------------------------------------------------------


def _check_name(value: object, what: str, *, wildcard: bool = False) -> str:
    if not isinstance(value, str):
        raise InputError(f"{what} must be a str, got {type(value).__name__} {value!r}")
    if wildcard and value == "*":
        return value
    if not _NAME.match(value):
        allowed = "letters, digits, '_' and '-'" + (" (or '*')" if wildcard else "")
        raise InputError(f"{what} {value!r} is not a valid name: use one or more of {allowed}")
    return value


def _topic_chunks(topic: object, *, wildcard: bool) -> list[str]:
    if not isinstance(topic, str):
        raise InputError(f"topic must be a str, got {type(topic).__name__} {topic!r}")
    if topic == "":
        raise InputError("topic '' is empty; expected chunks separated by '/', e.g. 'slam/state'")
    chunks = topic.split("/")
    for c in chunks:
        if c == "":
            raise InputError(
                f"topic {topic!r} has an empty chunk (leading, trailing or double '/')"
            )
        if c in ("*", "**"):
            if not wildcard:
                raise InputError(
                    f"topic {topic!r} contains the wildcard {c!r}; concrete keys (publish, "
                    "queryable replies, tokens) take no wildcards, use key_pattern() to subscribe"
                )
            continue
        if not _CHUNK.match(c):
            extra = " or a whole-chunk '*' / '**'" if wildcard else ""
            raise InputError(
                f"topic {topic!r} has the chunk {c!r}; chunks are letters, digits, '_', '-' "
                f"and '.'{extra} (no '$', '#', '?' or partial wildcards)"
            )
    return chunks


def _canonical(chunks: Sequence[str]) -> list[str]:
    """Zenoh canon form: in a run of wildcards, every ``*`` first and at most one ``**``."""
    out: list[str] = []
    i = 0
    while i < len(chunks):
        if chunks[i] not in ("*", "**"):
            out.append(chunks[i])
            i += 1
            continue
        singles, double = 0, False
        while i < len(chunks) and chunks[i] in ("*", "**"):
            singles += chunks[i] == "*"
            double |= chunks[i] == "**"
            i += 1
        out.extend(["*"] * singles + (["**"] if double else []))
    return out


def key_expr(robot: str, topic: str) -> str:
    """Return the concrete key expression ``cans/<robot>/<topic>``.

    This is the one function that builds the key expressions CANS publishes, replies and
    declares queryables on.

    Parameters
    ----------
    robot : str
        Robot name: letters, digits, ``_`` and ``-``.
    topic : str
        One of :class:`Topic` (``slam/state``, ...) or another ``/``-separated topic such as
        :func:`health_topic`. No wildcards, no empty chunks.

    Returns
    -------
    str
        E.g. ``key_expr("r0", Topic.STATE) == "cans/r0/slam/state"``.

    Raises
    ------
    InputError
        When a name is empty, contains a wildcard (``*``, ``**``, ``$``) or another character
        outside the allowed set.
    """
    _check_name(robot, "robot")
    chunks = _topic_chunks(str(topic) if isinstance(topic, Topic) else topic, wildcard=False)
    return "/".join([KEY_PREFIX, robot, *chunks])


def key_pattern(robot: str, topic: str) -> str:
    """Return a key expression that may contain wildcards, for subscribers and queries.

    Parameters
    ----------
    robot : str
        Robot name or ``*`` for every robot.
    topic : str
        Topic whose chunks may be ``*`` (exactly one chunk) or ``**`` (any number of chunks),
        e.g. ``health/*`` or ``**``. Partial wildcards (``sen*``) and ``$`` are rejected.

    Returns
    -------
    str
        The key expression in Zenoh canon form (``**/*`` is written ``*/**``, ``**/**`` as ``**``).
    """
    _check_name(robot, "robot", wildcard=True)
    chunks = _topic_chunks(str(topic) if isinstance(topic, Topic) else topic, wildcard=True)
    return "/".join([KEY_PREFIX, robot, *_canonical(chunks)])


def _cached_pattern(robot: str, topic: str) -> str:
    """:func:`key_pattern`, remembered for str arguments (a query runs it on every call)."""
    if isinstance(robot, str) and isinstance(topic, str):
        return _remembered_pattern(robot, topic)
    return key_pattern(robot, topic)


@functools.lru_cache(maxsize=256)
def _remembered_pattern(robot: str, topic: str) -> str:
    return key_pattern(robot, topic)


def health_topic(agent: str) -> str:
    """Return the health topic of an agent, ``health/<agent>``."""
    return f"{HEALTH}/{_check_name(agent, 'agent')}"


def liveliness_key(robot: str, agent: str) -> str:
    """Return the liveliness token key ``cans/<robot>/alive/<agent>`` of one agent."""
    return "/".join([KEY_PREFIX, _check_name(robot, "robot"), _ALIVE, _check_name(agent, "agent")])


def liveliness_pattern(robot: str = "*", agent: str = "*") -> str:
    """Return the key expression watching the tokens of ``agent`` (or ``*``) of ``robot`` (or ``*``)."""
    return "/".join(
        [
            KEY_PREFIX,
            _check_name(robot, "robot", wildcard=True),
            _ALIVE,
            _check_name(agent, "agent", wildcard=True),
        ]
    )


def split_key(key: str) -> tuple[str, str]:
    """Split a CANS key expression ``cans/<robot>/<topic>`` into ``(robot, topic)``.

    Raises
    ------
    InputError
        When ``key`` does not start with ``cans/<robot>/``.
    """
    parts = key.split("/", 2) if isinstance(key, str) else []
    if len(parts) != 3 or parts[0] != KEY_PREFIX or not parts[1] or not parts[2]:
        raise InputError(f"key expression {key!r} is not of the form cans/<robot>/<topic>")
    return parts[1], parts[2]


def key_intersects(a: str, b: str) -> bool:
    """True when two key expressions (with ``*`` / ``**`` wildcards) share at least one key.

    A concrete key ``k`` matches a pattern ``p`` exactly when ``key_intersects(k, p)``.
    """
    return _intersects(tuple(a.split("/")), tuple(b.split("/")))


@functools.lru_cache(maxsize=4096)
def _intersects(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if a and a[0] == "**":
        return _intersects(a[1:], b) or (len(b) > 0 and _intersects(a, b[1:]))
    if b and b[0] == "**":
        return _intersects(a, b[1:]) or (len(a) > 0 and _intersects(a[1:], b))
    if not a or not b:
        return not a and not b
    if a[0] == b[0] or a[0] == "*" or b[0] == "*":
        return _intersects(a[1:], b[1:])
    return False


def _is_concrete(key: str) -> bool:
    return not any(c in ("*", "**") for c in key.split("/"))


# --------------------------------------------------------------------------------------------
# Codec, callbacks, handles
# --------------------------------------------------------------------------------------------


class Codec(Protocol):
    """What the bus needs from a message codec (by default :mod:`cans.agents.runtime.messages`)."""

    DecodeError: type[Exception]

    def encode(self, msg: Any) -> bytes: ...

    def decode(self, data: bytes) -> Any: ...


def _default_codec() -> Codec:
    return importlib.import_module("cans.agents.runtime.messages")  # type: ignore[return-value]


#: ``callback(key, message)``: the concrete key expression the message was published on, and the
#: decoded message.
MessageCallback = Callable[[str, Any], None]
#: ``callback(robot, agent, alive)``: a liveliness token appeared (``True``) or vanished.
LivelinessCallback = Callable[[str, str, bool], None]
#: ``handler(key, request) -> reply``: ``key`` is the query's key expression, ``request`` the
#: decoded request message (``None`` when the query carried no payload). Return a message to
#: reply with, or ``None`` for no reply. A :class:`~cans.config.errors.CansError` raised by the
#: handler becomes an error reply carrying its message.
QueryHandler = Callable[[str, Any], Any]


class Subscription:
    """A handle on a declared subscriber, queryable or liveliness token; ``close()`` undeclares.

    Usable as a context manager. Closing twice is harmless.
    """

    def __init__(self, key: str, undeclare: Callable[[], None]) -> None:
        self.key = key
        self._undeclare: Callable[[], None] | None = undeclare
        self._lock = threading.Lock()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran."""
        return self._undeclare is None

    def close(self) -> None:
        """Undeclare (idempotent)."""
        with self._lock:
            undeclare, self._undeclare = self._undeclare, None
        if undeclare is not None:
            undeclare()

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.key!r}{', closed' if self.closed else ''})"


@dataclass(frozen=True)
class Reply:
    """One reply to :meth:`Bus.get`.

    Attributes
    ----------
    key : str
        Key expression the reply was sent on (an error reply: the queried key expression).
    message : object or None
        The decoded reply, ``None`` for an error reply.
    error : str or None
        The error text of an error reply (a malformed request, a rejected query), else ``None``.
    """

    key: str
    message: Any = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        """True for a successful reply."""
        return self.error is None


T = TypeVar("T")


class LatestValue(Generic[T]):
    """A one-slot mailbox that keeps only the newest message and counts the ones it overwrote.

    Subscribe it as a :data:`MessageCallback` (or let :meth:`Bus.latest` do that). A consumer
    slower than its producer calls :meth:`take` when it is ready and gets the newest message; the
    messages replaced before anyone took them are counted in :attr:`dropped`. Thread-safe: Zenoh
    calls it from its own threads while the agent takes from its loop.

    Attributes
    ----------
    received : int
        Messages put into the mailbox.
    dropped : int
        Messages overwritten before they were taken (``received - taken - pending``).
    taken : int
        Messages handed out by :meth:`take` / :meth:`wait`.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._value: T | None = None
        self._key: str | None = None
        self._pending = False
        self.received = 0
        self.dropped = 0
        self.taken = 0
        self.subscription: Subscription | None = None

    def __call__(self, key: str, msg: T) -> None:
        with self._cond:
            if self._pending:
                self.dropped += 1
            self._value, self._key, self._pending = msg, key, True
            self.received += 1
            self._cond.notify_all()

    @property
    def pending(self) -> bool:
        """True when a message waits to be taken."""
        with self._cond:
            return self._pending

    def take(self) -> T | None:
        """Return the newest message not yet taken and clear the slot, or ``None``."""
        with self._cond:
            return self._take_locked()

    def take_with_key(self) -> tuple[str, T] | None:
        """Like :meth:`take`, with the key expression the message came on."""
        with self._cond:
            key = self._key
            msg = self._take_locked()
            return None if key is None or msg is None else (key, msg)

    def _take_locked(self) -> T | None:
        if not self._pending:
            return None
        self._pending = False
        self.taken += 1
        value, self._value, self._key = self._value, None, None
        return value

    def peek(self) -> T | None:
        """Return the pending message without taking it (``None`` when the slot is empty)."""
        with self._cond:
            return self._value if self._pending else None

    def wait(self, timeout_s: float) -> T | None:
        """Take the newest message, waiting at most ``timeout_s`` seconds for one to arrive."""
        if not timeout_s >= 0:
            raise InputError(f"timeout_s must be >= 0 seconds, got {timeout_s!r}")
        with self._cond:
            self._cond.wait_for(lambda: self._pending, timeout=timeout_s)
            return self._take_locked()

    def stats(self) -> dict[str, int]:
        """``{"received", "taken", "dropped", "pending"}`` for run summaries."""
        with self._cond:
            return {
                "received": self.received,
                "taken": self.taken,
                "dropped": self.dropped,
                "pending": int(self._pending),
            }

    def close(self) -> None:
        """Undeclare the subscription feeding this mailbox, if any."""
        if self.subscription is not None:
            self.subscription.close()


# --------------------------------------------------------------------------------------------
# The interface
# --------------------------------------------------------------------------------------------


class Bus(ABC):
    """The interface every agent talks through.

    Topics are relative to the bus's robot (``bus.publish(Topic.STATE, msg)`` publishes on
    ``cans/<robot>/slam/state``); subscriptions and queries may name another robot or ``*``.

    Parameters
    ----------
    config : BusConfig, optional
        Robot name, endpoints, largest accepted message (defaults when omitted).
    codec : Codec, optional
        Message codec; defaults to :mod:`cans.agents.runtime.messages`.
    """

    def __init__(self, config: BusConfig | None = None, *, codec: Codec | None = None) -> None:
        if config is None:
            config = BusConfig()
        if not isinstance(config, BusConfig):
            raise InputError(f"config must be a BusConfig, got {type(config).__name__}")
        self.config = config
        self._codec = codec if codec is not None else _default_codec()
        self._drops: Counter[tuple[str, str]] = Counter()
        self._logged: set[str] = set()
        self._stat_lock = threading.Lock()
        self._closed = False

    # -- identity and bookkeeping -----------------------------------------------------------

    @property
    def robot(self) -> str:
        """The robot name this bus publishes for."""
        return self.config.robot

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran."""
        return self._closed

    def drop_counts(self) -> dict[tuple[str, str], int]:
        """Dropped inputs so far, ``{(key expression, kind): count}``.

        Kinds: ``decode:<error kind>`` (a payload the codec rejected), ``oversized`` (larger than
        ``max_message_bytes``), ``callback:<exception>`` (a subscriber raised, Zenoh only),
        ``reply:<...>`` (an undecodable reply to :meth:`get`), ``request:<...>`` (an undecodable
        query), ``rejected:<exception>`` (a query handler refused the request).
        """
        with self._stat_lock:
            return dict(self._drops)

    def drop_summary(self) -> dict[str, dict[str, int]]:
        """:meth:`drop_counts` nested for JSON (``summary.json``): ``{key: {kind: count}}``."""
        out: dict[str, dict[str, int]] = {}
        for (key, kind), n in sorted(self.drop_counts().items()):
            out.setdefault(key, {})[kind] = n
        return out

    def dropped_total(self) -> int:
        """Sum of :meth:`drop_counts`."""
        with self._stat_lock:
            return sum(self._drops.values())

    def _count(self, key: str, kind: str, detail: str, *, exc_info: bool = False) -> None:
        with self._stat_lock:
            self._drops[(key, kind)] += 1
            first = kind not in self._logged
            self._logged.add(kind)
        if first:
            _log.warning(
                "bus %s: dropped a message on %s (%s): %s; further drops of this kind are "
                "only counted",
                self.robot,
                key,
                kind,
                detail,
                exc_info=exc_info,
            )

    def _check_open(self) -> None:
        if self._closed:
            raise BusError(f"the {type(self).__name__} of robot {self.robot!r} is closed")

    # -- codec ---------------------------------------------------------------------------------

    def _encode(self, msg: Any) -> bytes:
        data = self._codec.encode(msg)
        if len(data) > self.config.max_message_bytes:
            raise InputError(
                f"{type(msg).__name__} encodes to {len(data)} bytes, more than "
                f"bus.max_message_bytes = {self.config.max_message_bytes}"
            )
        return data

    def _decode(self, key: str, data: bytes, where: str) -> tuple[bool, Any]:
        """Decode ``data``: ``(True, message)``, or on failure, counted under ``where``,
        ``(False, why)`` with ``why`` the decoder's own words (``"<kind>: <message>"``, the
        text of a ``malformed request`` error reply)."""
        if len(data) > self.config.max_message_bytes:
            why = f"{len(data)} bytes > max_message_bytes {self.config.max_message_bytes}"
            self._count(key, f"{where}oversized", why)
            return False, f"oversized: {why}"
        try:
            return True, self._codec.decode(data)
        except self._codec.DecodeError as exc:
            kind = getattr(exc, "kind", None) or type(exc).__name__
            why = str(exc) or type(exc).__name__
            self._count(key, f"{where}decode:{kind}", why)
            return False, f"{kind}: {why}"
        except Exception as exc:  # the codec promises DecodeError only; never let others escape
            self._count(
                key, f"{where}decode:unexpected-{type(exc).__name__}", str(exc), exc_info=True
            )
            return False, f"unexpected: {type(exc).__name__}"

    # -- the contract ------------------------------------------------------------------------

    def publish(self, topic: str, msg: Any) -> None:
        """Encode ``msg`` and publish it on ``cans/<robot>/<topic>``."""
        self.publish_bytes(topic, self._encode(msg))

    @abstractmethod
    def publish_bytes(self, topic: str, data: bytes) -> None:
        """Publish raw bytes on ``cans/<robot>/<topic>`` (tests inject garbage with this)."""

    @abstractmethod
    def subscribe(
        self, topic: str, callback: MessageCallback, *, robot: str | None = None
    ) -> Subscription:
        """Call ``callback(key, message)`` for every decodable message matching the pattern.

        ``topic`` may contain ``*`` / ``**`` chunks; ``robot`` defaults to this bus's robot and
        may be ``*``.
        """

    def latest(self, topic: str, *, robot: str | None = None) -> LatestValue[Any]:
        """Subscribe a :class:`LatestValue` mailbox to ``topic`` and return it."""
        box: LatestValue[Any] = LatestValue()
        box.subscription = self.subscribe(topic, box, robot=robot)
        return box

    @abstractmethod
    def declare_queryable(
        self,
        topic: str,
        handler: QueryHandler,
        *,
        admit: Callable[[], Any] | None = None,
        direct: bool = False,
    ) -> Subscription:
        """Answer queries on ``cans/<robot>/<topic>`` with ``handler(key, request)``.

        ``admit``, when given, is called first, before the request is decoded: None lets the
        query through to ``handler``; a message is the reply instead (load shedding that costs
        no decoding; a message returned again and again is encoded once).

        ``direct=True`` runs ``admit`` and ``handler`` on the thread that received the query
        (Zenoh's network thread) instead of handing each query over to a Python thread: one
        thread wake-up less per query, for handlers that are short and never block (the query
        agent's). The in-process bus answers synchronously either way.
        """

    def get(
        self,
        topic: str,
        request: Any = None,
        *,
        robot: str | None = None,
        timeout_s: float = 1.0,
    ) -> list[Reply]:
        """Query every queryable matching ``cans/<robot>/<topic>`` and return their replies.

        ``request`` is encoded with the codec (``None`` sends no payload). Undecodable replies are
        counted and left out, except a reply of another schema version, which comes back as
        an error reply ``a reply of another version (version: ...)`` naming both versions;
        error replies come back with :attr:`Reply.error` set.
        """
        payload = None if request is None else self._encode(request)
        return self.get_bytes(topic, payload, robot=robot, timeout_s=timeout_s)

    @abstractmethod
    def get_bytes(
        self,
        topic: str,
        payload: bytes | None,
        *,
        robot: str | None = None,
        timeout_s: float = 1.0,
    ) -> list[Reply]:
        """Like :meth:`get` with a raw request payload (tests send malformed queries with it)."""

    @abstractmethod
    def declare_token(self, agent: str) -> Subscription:
        """Declare the liveliness token ``cans/<robot>/alive/<agent>``; ``close()`` withdraws it."""

    @abstractmethod
    def subscribe_liveliness(
        self,
        callback: LivelinessCallback,
        *,
        agent: str = "*",
        robot: str | None = None,
        history: bool = True,
    ) -> Subscription:
        """Call ``callback(robot, agent, alive)`` when a matching token appears or vanishes.

        With ``history`` the tokens already alive are reported first.
        """

    @abstractmethod
    def alive_agents(self, *, robot: str | None = None, timeout_s: float = 1.0) -> list[str]:
        """Sorted names of the agents of ``robot`` whose liveliness token is alive now."""

    @abstractmethod
    def wait_for_subscriber(self, topic: str, timeout_s: float) -> bool:
        """Wait until some subscriber matches ``cans/<robot>/<topic>``; True when one does."""

    @abstractmethod
    def wait_for_queryable(self, topic: str, timeout_s: float, *, robot: str | None = None) -> bool:
        """Wait until some queryable matches ``cans/<robot>/<topic>``; True when one does."""

    @abstractmethod
    def _close(self) -> None:
        """Release the implementation's resources (called once)."""

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # -- helpers shared by the implementations ----------------------------------------------

    def _robot_or_self(self, robot: str | None) -> str:
        return self.robot if robot is None else robot


def _parse_liveliness_key(key: str) -> tuple[str, str] | None:
    parts = key.split("/")
    if len(parts) == 4 and parts[0] == KEY_PREFIX and parts[2] == _ALIVE:
        return parts[1], parts[3]
    return None


def _other_version(why: str) -> str:
    """The error of a reply that decodes but is of another schema version (``why``: the
    decoder's ``"version: ..."``): kept as an error reply rather than dropped, so the caller
    learns that it and the answering side are of different builds."""
    return f"a reply of another version ({why})"[:1000]


def _malformed(why: str) -> str:
    """The text of the error reply to a request that does not decode: ``malformed request
    (<DecodeError kind>): <the decoder's message>``, at most 1000 characters."""
    return f"malformed request ({why})"[:1000] if not why.startswith("malformed") else why


def _check_handlers(handler: object, admit: object) -> None:
    if not callable(handler):
        raise InputError(f"handler must be callable, got {type(handler).__name__}")
    if admit is not None and not callable(admit):
        raise InputError(f"admit must be callable or None, got {type(admit).__name__}")


def _check_timeout(timeout_s: float) -> float:
    if not isinstance(timeout_s, int | float) or not timeout_s >= 0:
        raise InputError(f"timeout_s must be a number >= 0 (seconds), got {timeout_s!r}")
    return float(timeout_s)


def _check_bytes(data: object, what: str) -> bytes:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise InputError(f"{what} must be bytes, got {type(data).__name__}")
    return bytes(data)


# --------------------------------------------------------------------------------------------
# In-process implementation
# --------------------------------------------------------------------------------------------


class InProcessBus(Bus):
    """A deterministic, single-threaded bus for lockstep runs and tests.

    Delivery is synchronous: :meth:`publish` returns after every matching subscriber ran, in the
    order the subscriptions were made. A publish made from inside a callback is queued and
    delivered, first in first out, after the current delivery and still before the outermost
    ``publish`` returns (breadth first, no unbounded recursion). A payload is decoded once per
    publish and the same (immutable) message object goes to every subscriber. Queryables answer
    :meth:`get` synchronously, in declaration order; liveliness tokens live in a table of this bus.

    Exceptions raised by subscriber callbacks propagate to the publisher: in a lockstep run a
    bug in an agent should stop the run where it happened. Not thread-safe (only
    :class:`LatestValue` is).

    Several ``InProcessBus`` objects can share one network by passing ``network=`` the
    :attr:`network` of the first, e.g. to simulate two robots.
    """

    def __init__(
        self,
        config: BusConfig | None = None,
        *,
        codec: Codec | None = None,
        network: _InProcessNetwork | None = None,
    ) -> None:
        super().__init__(config, codec=codec)
        self.network = network if network is not None else _InProcessNetwork()
        self._mine: list[Subscription] = []

    def _own(self, sub: Subscription) -> Subscription:
        self._mine.append(sub)
        return sub

    def publish_bytes(self, topic: str, data: bytes) -> None:
        self._check_open()
        key = key_expr(self.robot, topic)
        self.network.deliver(self, key, _check_bytes(data, "data"))

    def subscribe(
        self, topic: str, callback: MessageCallback, *, robot: str | None = None
    ) -> Subscription:
        self._check_open()
        if not callable(callback):
            raise InputError(f"callback must be callable, got {type(callback).__name__}")
        pattern = key_pattern(self._robot_or_self(robot), topic)
        return self._own(self.network.add("sub", pattern, (self, callback)))

    def declare_queryable(
        self,
        topic: str,
        handler: QueryHandler,
        *,
        admit: Callable[[], Any] | None = None,
        direct: bool = False,
    ) -> Subscription:
        self._check_open()
        _check_handlers(handler, admit)
        key = key_pattern(self.robot, topic)
        return self._own(self.network.add("queryable", key, (self, handler, admit)))

    def get_bytes(
        self,
        topic: str,
        payload: bytes | None,
        *,
        robot: str | None = None,
        timeout_s: float = 1.0,
    ) -> list[Reply]:
        self._check_open()
        _check_timeout(timeout_s)
        selector = key_pattern(self._robot_or_self(robot), topic)
        if payload is not None:
            payload = _check_bytes(payload, "payload")
        replies: list[Reply] = []
        for qkey, (owner, handler, admit) in self.network.matching("queryable", selector):
            reply_key = qkey if _is_concrete(qkey) else selector
            reply = owner._answer(reply_key, selector, payload, handler, admit)
            if reply is None:
                continue
            if reply.ok:
                ok, msg = self._decode(reply.key, reply.message, "reply:")
                if not ok:
                    if msg.startswith("version:"):  # the answer of another build: say so
                        replies.append(Reply(reply.key, error=_other_version(msg)))
                    continue
                reply = Reply(reply.key, msg)
            replies.append(reply)
        return replies

    def _answer(
        self,
        reply_key: str,
        query_key: str,
        payload: bytes | None,
        handler: QueryHandler,
        admit: Callable[[], Any] | None = None,
    ) -> Reply | None:
        """Run a handler the way the Zenoh queryable does; ``message`` holds encoded bytes."""
        try:
            refusal = None if admit is None else admit()
        except Exception as exc:  # as on Zenoh's thread: counted, an error reply
            self._count(query_key, f"callback:{type(exc).__name__}", str(exc), exc_info=True)
            return Reply(query_key, error=f"internal error: {type(exc).__name__}")
        if refusal is not None:
            if not _is_concrete(reply_key):
                return Reply(query_key, error="the queryable's key expression is not concrete")
            return Reply(reply_key, self._encode(refusal))
        request = None
        if payload is not None:
            ok, request = self._decode(query_key, payload, "request:")
            if not ok:
                return Reply(query_key, error=_malformed(request))
        try:
            answer = handler(query_key, request)
        except CansError as exc:
            self._count(query_key, f"rejected:{type(exc).__name__}", str(exc))
            return Reply(query_key, error=f"{type(exc).__name__}: {exc}")
        if answer is None:
            return None
        if not _is_concrete(reply_key):
            return Reply(query_key, error="the queryable's key expression is not concrete")
        return Reply(reply_key, self._encode(answer))

    def declare_token(self, agent: str) -> Subscription:
        self._check_open()
        return self._own(self.network.add_token(liveliness_key(self.robot, agent)))

    def subscribe_liveliness(
        self,
        callback: LivelinessCallback,
        *,
        agent: str = "*",
        robot: str | None = None,
        history: bool = True,
    ) -> Subscription:
        self._check_open()
        if not callable(callback):
            raise InputError(f"callback must be callable, got {type(callback).__name__}")
        pattern = liveliness_pattern(self._robot_or_self(robot), agent)
        sub = self._own(self.network.add("alive", pattern, callback))
        if history:
            for key in self.network.tokens_matching(pattern):
                robot_name, agent_name = _parse_liveliness_key(key)  # type: ignore[misc]
                callback(robot_name, agent_name, True)
        return sub

    def alive_agents(self, *, robot: str | None = None, timeout_s: float = 1.0) -> list[str]:
        self._check_open()
        _check_timeout(timeout_s)
        pattern = liveliness_pattern(_check_name(self._robot_or_self(robot), "robot"), "*")
        return sorted(
            _parse_liveliness_key(k)[1]  # type: ignore[index]
            for k in self.network.tokens_matching(pattern)
        )

    def wait_for_subscriber(self, topic: str, timeout_s: float) -> bool:
        self._check_open()
        _check_timeout(timeout_s)
        return bool(self.network.matching("sub", key_expr(self.robot, topic)))

    def wait_for_queryable(self, topic: str, timeout_s: float, *, robot: str | None = None) -> bool:
        self._check_open()
        _check_timeout(timeout_s)
        return bool(
            self.network.matching("queryable", key_pattern(self._robot_or_self(robot), topic))
        )

    def _close(self) -> None:
        for sub in reversed(self._mine):
            sub.close()
        self._mine.clear()


class _InProcessNetwork:
    """The shared state of in-process buses: declarations in order, tokens, the delivery queue."""

    def __init__(self) -> None:
        self._next_id = 0
        self._decl: dict[str, dict[int, tuple[str, Any]]] = {
            "sub": {},
            "queryable": {},
            "alive": {},
        }
        self._tokens: dict[int, str] = {}
        self._queue: deque[tuple[Bus, str, bytes]] = deque()
        self._delivering = False

    def _new_id(self) -> int:
        self._next_id += 1
        return self._next_id

    def add(self, kind: str, key: str, entry: Any) -> Subscription:
        i = self._new_id()
        self._decl[kind][i] = (key, entry)
        return Subscription(key, lambda: self._decl[kind].pop(i, None))

    def matching(self, kind: str, key: str) -> list[tuple[str, Any]]:
        # dicts keep insertion order: declaration order.
        return [(k, e) for k, e in list(self._decl[kind].values()) if key_intersects(k, key)]

    def add_token(self, key: str) -> Subscription:
        i = self._new_id()
        self._tokens[i] = key
        self._notify_alive(key, True)

        def withdraw() -> None:
            if self._tokens.pop(i, None) is not None and key not in self._tokens.values():
                self._notify_alive(key, False)

        return Subscription(key, withdraw)

    def tokens_matching(self, pattern: str) -> list[str]:
        return sorted({k for k in self._tokens.values() if key_intersects(k, pattern)})

    def _notify_alive(self, key: str, alive: bool) -> None:
        if alive and list(self._tokens.values()).count(key) > 1:
            return  # a second token on the same key changes nothing that can be observed
        robot, agent = _parse_liveliness_key(key)  # type: ignore[misc]
        for _pattern, callback in self.matching("alive", key):
            callback(robot, agent, alive)

    def deliver(self, sender: Bus, key: str, data: bytes) -> None:
        self._queue.append((sender, key, data))
        if self._delivering:
            return
        self._delivering = True
        try:
            while self._queue:
                sender_, key_, data_ = self._queue.popleft()
                targets = self.matching("sub", key_)
                if not targets:
                    continue
                # decode once per receiving bus (each counts its own drops)
                decoded: dict[int, tuple[bool, Any]] = {}
                for _pattern, (owner, callback) in targets:
                    if id(owner) not in decoded:
                        decoded[id(owner)] = owner._decode(key_, data_, "")
                    ok, msg = decoded[id(owner)]
                    if ok:
                        callback(key_, msg)
        finally:
            self._delivering = False
            self._queue.clear()


# --------------------------------------------------------------------------------------------
# Zenoh implementation
# --------------------------------------------------------------------------------------------


def _endpoint_host(endpoint: str) -> str:
    rest = endpoint.split("/", 1)[1] if "/" in endpoint else ""
    rest = rest.split("#", 1)[0]
    if rest.startswith("["):
        return rest[1:].split("]", 1)[0]
    return rest.rsplit(":", 1)[0] if ":" in rest else rest


def zenoh_config(
    bus_config: BusConfig | None = None,
    *,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    shared_memory: bool = True,
) -> Any:
    """Build the ``zenoh.Config`` of a CANS session. The only place Zenoh configs are made.

    It always sets the mode, turns multicast scouting and gossip off, and names the listen and
    connect endpoints explicitly, so a session never listens on every interface and never
    discovers peers by itself: it reaches exactly the endpoints given.

    Parameters
    ----------
    bus_config : BusConfig, optional
        ``mode``, ``listen`` (default ``["tcp/127.0.0.1:7447"]``) and ``connect`` (default
        ``[]``); defaults when omitted.
    listen, connect : sequence of str, optional
        Endpoints replacing those of ``bus_config`` (``[]`` for a session that only connects).
    shared_memory : bool
        Zenoh's shared-memory transport (``transport/shared_memory/enabled``): payloads over
        3 KB to a process on the same host go through ``/dev/shm``. On for the agents and
        their router (a 2.15 MB frame hop takes 1.5 ms with it and 12.8 ms without, measured
        under load); off for sessions that only exchange small messages or live briefly (the
        supervisor's own, ``cans query``), which then create and map no segment at all
        (:mod:`cans.agents.runtime.segments`).

    Returns
    -------
    zenoh.Config

    Raises
    ------
    ConfigError
        When an endpoint is malformed, has no host, or names the unspecified IPv4 or IPv6
        address (all interfaces).
    """
    import zenoh

    cfg = BusConfig() if bus_config is None else bus_config
    if not isinstance(cfg, BusConfig):
        raise InputError(f"bus_config must be a BusConfig, got {type(cfg).__name__}")
    endpoints = {
        "listen": list(cfg.listen) if listen is None else _endpoint_list(listen, "listen"),
        "connect": list(cfg.connect) if connect is None else _endpoint_list(connect, "connect"),
    }
    try:  # the BusConfig validators check the form and reject the unspecified address
        BusConfig(**{**cfg.model_dump(), **endpoints})
    except ValueError as exc:
        raise ConfigError(f"bus endpoints rejected: {exc}") from exc
    for what, eps in endpoints.items():
        for e in eps:
            if _endpoint_host(e) == "":
                raise ConfigError(
                    f"bus.{what} endpoint {e!r} names no host (Zenoh would bind every "
                    "interface); name one, e.g. tcp/127.0.0.1:7447"
                )
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(cfg.mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(endpoints["listen"]))
    c.insert_json5("connect/endpoints", json.dumps(endpoints["connect"]))
    c.insert_json5("transport/shared_memory/enabled", "true" if shared_memory else "false")
    return c


def _endpoint_list(value: Sequence[str], what: str) -> list[str]:
    if isinstance(value, str) or not all(isinstance(e, str) for e in value):
        raise ConfigError(f"{what} must be a list of endpoint strings, got {value!r}")
    return list(value)


#: Whether a :class:`ZenohBus` opened without ``shared_memory=`` uses Zenoh's shared memory.
#: The agents rely on it (frames); the test suite sets it to False for its own process.
SHARED_MEMORY_DEFAULT = True

#: The Zenoh buses not closed yet (strong references: a forgotten bus is closed at exit).
_OPEN_BUSES: set[ZenohBus] = set()


def _close_open_buses() -> None:
    """Close every Zenoh bus still open; run when the interpreter exits, before it waits for
    the non-daemon threads (where zenoh-python's callback threads would keep it forever)."""
    for bus in list(_OPEN_BUSES):
        try:
            bus.close()
        except Exception as exc:  # at exit: report, close the others
            _log.warning("closing a Zenoh bus at exit failed: %s", exc)


@functools.cache
def _register_exit_hook() -> None:
    """Have :func:`_close_open_buses` run at exit (once per process)."""
    # threading's own exit hook runs before the non-daemon threads are joined; atexit runs
    # after, which is too late (kept as the fallback where the hook does not exist)
    register = getattr(threading, "_register_atexit", None)
    try:
        if register is not None:
            register(_close_open_buses)
            return
    except RuntimeError:  # registered during interpreter shutdown
        pass
    import atexit

    atexit.register(_close_open_buses)


def _track_open_bus(bus: ZenohBus) -> None:
    _OPEN_BUSES.add(bus)
    _register_exit_hook()


class ZenohBus(Bus):
    """A bus over an eclipse-zenoh 1.x session.

    Parameters
    ----------
    config : BusConfig, optional
        Robot, mode, endpoints, largest message.
    listen, connect : sequence of str, optional
        Override the endpoints of ``config`` (see :func:`zenoh_config`).
    codec : Codec, optional
        Message codec; defaults to :mod:`cans.agents.runtime.messages`.
    shared_memory : bool, optional
        Zenoh's shared-memory transport (see :func:`zenoh_config`); default
        :data:`SHARED_MEMORY_DEFAULT` (on). A process that opened a session with it leaves
        that session's segments in ``/dev/shm`` when it ends (Zenoh does not remove them), so
        the test suite turns the default off for its own process (``tests/conftest.py``).

    Notes
    -----
    Callbacks run on Zenoh's threads. Every callback is wrapped: undecodable payloads and
    exceptions raised by user callbacks are counted and logged once per kind, never propagated
    into Zenoh. Samples reach one subscriber in the order one publisher sent them; callbacks of
    different subscribers, or for different remote publishers, may run concurrently, so shared
    state needs a lock (:class:`LatestValue` has one). Use as a context manager
    (``with ZenohBus(cfg) as bus:``) or call :meth:`close`.

    A bus still open when the interpreter exits is closed then (:func:`_close_open_buses`).
    zenoh-python (1.10) runs each Python callback on a non-daemon thread of its own that only
    ends when the session closes, so a process that forgot to close its session never exited:
    Python waits for those threads before it runs ``atexit`` handlers.
    """

    def __init__(
        self,
        config: BusConfig | None = None,
        *,
        listen: Sequence[str] | None = None,
        connect: Sequence[str] | None = None,
        codec: Codec | None = None,
        shared_memory: bool | None = None,
    ) -> None:
        super().__init__(config, codec=codec)
        if shared_memory is None:
            shared_memory = SHARED_MEMORY_DEFAULT
        import zenoh

        self._z = zenoh
        self._encoding = zenoh.Encoding("application/msgpack")
        self._text = zenoh.Encoding("text/plain;charset=utf-8")  # error replies
        self._publishers: dict[str, Any] = {}
        self._handles: list[Subscription] = []
        self._lock = threading.Lock()
        zconf = zenoh_config(
            self.config, listen=listen, connect=connect, shared_memory=shared_memory
        )
        self.listen = list(self.config.listen if listen is None else listen)
        self.connect = list(self.config.connect if connect is None else connect)
        try:
            self._session = zenoh.open(zconf)
        except zenoh.ZError as exc:
            self._closed = True
            raise BusError(
                f"cannot open a Zenoh session (listen {self.listen}, connect {self.connect}): {exc}"
            ) from exc
        _track_open_bus(self)

    def __enter__(self) -> ZenohBus:
        return self

    @property
    def session(self) -> Any:
        """The underlying ``zenoh.Session`` (for shared memory or other advanced uses)."""
        return self._session

    def _own(self, key: str, entity: Any) -> Subscription:
        sub = Subscription(key, lambda: self._undeclare(entity))
        with self._lock:
            self._handles.append(sub)
        return sub

    def _undeclare(self, entity: Any) -> None:
        if self._session.is_closed():
            return
        try:
            entity.undeclare()
        except self._z.ZError as exc:
            _log.debug("undeclare failed: %s", exc)

    def _publisher(self, key: str) -> Any:
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = self._session.declare_publisher(key, encoding=self._encoding)
                self._publishers[key] = pub
            return pub

    def publish_bytes(self, topic: str, data: bytes) -> None:
        self._check_open()
        key = key_expr(self.robot, topic)
        data = _check_bytes(data, "data")
        try:
            self._publisher(key).put(data)
        except self._z.ZError as exc:
            raise BusError(f"publish on {key} failed: {exc}") from exc

    def subscribe(
        self, topic: str, callback: MessageCallback, *, robot: str | None = None
    ) -> Subscription:
        self._check_open()
        if not callable(callback):
            raise InputError(f"callback must be callable, got {type(callback).__name__}")
        pattern = key_pattern(self._robot_or_self(robot), topic)

        def on_sample(sample: Any) -> None:
            key = str(sample.key_expr)
            try:
                if sample.kind != self._z.SampleKind.PUT:
                    return
                ok, msg = self._decode(key, sample.payload.to_bytes(), "")
                if ok:
                    callback(key, msg)
            except Exception as exc:  # never raise into Zenoh's thread
                self._count(key, f"callback:{type(exc).__name__}", str(exc), exc_info=True)

        return self._own(pattern, self._session.declare_subscriber(pattern, on_sample))

    def declare_queryable(
        self,
        topic: str,
        handler: QueryHandler,
        *,
        admit: Callable[[], Any] | None = None,
        direct: bool = False,
    ) -> Subscription:
        self._check_open()
        _check_handlers(handler, admit)
        qkey = key_pattern(self.robot, topic)
        # Replies of a concrete queryable go out on its own key, parsed once here.
        reply_ke = self._z.KeyExpr(qkey) if _is_concrete(qkey) else None
        refusals: list[tuple[Any, bytes]] = []  # the last refusal and its bytes

        def refuse(query: Any, refusal: Any) -> None:
            if reply_ke is None:
                query.reply_err(
                    b"the queryable's key expression is not concrete", encoding=self._text
                )
                return
            if not refusals or refusals[0][0] is not refusal:
                refusals[:] = [(refusal, self._encode(refusal))]
            query.reply(reply_ke, refusals[0][1], encoding=self._encoding)

        def on_query(query: Any) -> None:
            with query:
                key = qkey
                try:
                    refusal = None if admit is None else admit()
                    if refusal is not None:
                        refuse(query, refusal)
                        return
                    key = str(query.key_expr)
                    self._serve(query, key, key if reply_ke is None else reply_ke, handler)
                except Exception as exc:  # never raise into Zenoh's thread
                    self._count(key, f"callback:{type(exc).__name__}", str(exc), exc_info=True)
                    try:
                        query.reply_err(
                            f"internal error: {type(exc).__name__}".encode(), encoding=self._text
                        )
                    except self._z.ZError:
                        pass

        # direct: the callback runs on the receiving thread (zenoh-python's indirect=False)
        target = self._z.handlers.Callback(on_query, indirect=False) if direct else on_query
        return self._own(qkey, self._session.declare_queryable(qkey, target))

    def _serve(self, query: Any, key: str, reply_key: Any, handler: QueryHandler) -> None:
        """Decode, answer and reply to one query; ``reply_key`` is the queryable's own
        ``zenoh.KeyExpr``, or (for a wildcard queryable) the query's key as a str."""
        payload = query.payload
        request = None
        if payload is not None:
            ok, request = self._decode(key, payload.to_bytes(), "request:")
            if not ok:
                query.reply_err(_malformed(request).encode(), encoding=self._text)
                return
        try:
            answer = handler(key, request)
        except CansError as exc:
            self._count(key, f"rejected:{type(exc).__name__}", str(exc))
            query.reply_err(f"{type(exc).__name__}: {exc}".encode(), encoding=self._text)
            return
        if answer is None:
            return
        if isinstance(reply_key, str) and not _is_concrete(reply_key):
            query.reply_err(b"the queryable's key expression is not concrete", encoding=self._text)
            return
        query.reply(reply_key, self._encode(answer), encoding=self._encoding)

    def get_bytes(
        self,
        topic: str,
        payload: bytes | None,
        *,
        robot: str | None = None,
        timeout_s: float = 1.0,
    ) -> list[Reply]:
        self._check_open()
        timeout = _check_timeout(timeout_s)
        selector = _cached_pattern(self._robot_or_self(robot), topic)
        kwargs: dict[str, Any] = {
            "timeout": timeout,
            "consolidation": self._z.ConsolidationMode.NONE,
            "target": self._z.QueryTarget.ALL,
        }
        if payload is not None:
            kwargs["payload"] = _check_bytes(payload, "payload")
            kwargs["encoding"] = self._encoding
        try:
            handler = self._session.get(selector, **kwargs)
            raw = list(handler)
        except self._z.ZError as exc:
            raise BusError(f"query on {selector} failed: {exc}") from exc
        replies: list[Reply] = []
        for r in raw:
            if r.ok is not None:
                key = str(r.ok.key_expr)
                ok, msg = self._decode(key, r.ok.payload.to_bytes(), "reply:")
                if ok:
                    replies.append(Reply(key, msg))
                elif msg.startswith("version:"):  # the answer of another build: say so
                    replies.append(Reply(key, error=_other_version(msg)))
            else:
                text = r.err.payload.to_bytes().decode("utf-8", "replace")
                replies.append(Reply(selector, error=text))
        return replies

    def declare_token(self, agent: str) -> Subscription:
        self._check_open()
        key = liveliness_key(self.robot, agent)
        return self._own(key, self._session.liveliness().declare_token(key))

    def subscribe_liveliness(
        self,
        callback: LivelinessCallback,
        *,
        agent: str = "*",
        robot: str | None = None,
        history: bool = True,
    ) -> Subscription:
        self._check_open()
        if not callable(callback):
            raise InputError(f"callback must be callable, got {type(callback).__name__}")
        pattern = liveliness_pattern(self._robot_or_self(robot), agent)

        def on_sample(sample: Any) -> None:
            key = str(sample.key_expr)
            try:
                parsed = _parse_liveliness_key(key)
                if parsed is not None:
                    callback(parsed[0], parsed[1], sample.kind == self._z.SampleKind.PUT)
            except Exception as exc:  # never raise into Zenoh's thread
                self._count(key, f"callback:{type(exc).__name__}", str(exc), exc_info=True)

        sub = self._session.liveliness().declare_subscriber(pattern, on_sample, history=history)
        return self._own(pattern, sub)

    def alive_agents(self, *, robot: str | None = None, timeout_s: float = 1.0) -> list[str]:
        self._check_open()
        timeout = _check_timeout(timeout_s)
        pattern = liveliness_pattern(_check_name(self._robot_or_self(robot), "robot"), "*")
        names = set()
        for r in self._session.liveliness().get(pattern, timeout=timeout):
            if r.ok is not None:
                parsed = _parse_liveliness_key(str(r.ok.key_expr))
                if parsed is not None:
                    names.add(parsed[1])
        return sorted(names)

    def _wait_matching(self, entity: Any, timeout_s: float) -> bool:
        event = threading.Event()

        def on_status(status: Any) -> None:
            if status.matching:
                event.set()

        listener = entity.declare_matching_listener(on_status)
        try:
            return entity.matching_status.matching or event.wait(timeout_s)
        finally:
            listener.undeclare()

    def wait_for_subscriber(self, topic: str, timeout_s: float) -> bool:
        self._check_open()
        timeout = _check_timeout(timeout_s)
        return self._wait_matching(self._publisher(key_expr(self.robot, topic)), timeout)

    def wait_for_queryable(self, topic: str, timeout_s: float, *, robot: str | None = None) -> bool:
        self._check_open()
        timeout = _check_timeout(timeout_s)
        selector = key_pattern(self._robot_or_self(robot), topic)
        querier = self._session.declare_querier(selector, target=self._z.QueryTarget.ALL)
        try:
            return self._wait_matching(querier, timeout)
        finally:
            querier.undeclare()

    def _close(self) -> None:
        with self._lock:
            handles, self._handles = self._handles, []
            publishers, self._publishers = list(self._publishers.values()), {}
        for h in reversed(handles):
            h.close()
        for p in publishers:
            self._undeclare(p)
        self._session.close()
        _OPEN_BUSES.discard(self)
