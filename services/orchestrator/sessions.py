"""Session state: one interface, an in-process store and a Redis store.

A session is a small JSON-able record: its options (``session_options.py``), its client's name, counters
(steps, fallbacks, dropped observations, steps a trigger flagged: the skip budget's), the last ``seq`` served and created / last-seen wall-clock
times. Orchestrator replicas keep nothing else, so any replica (or a restarted process) that reaches the
same Redis continues any session.

Every update is atomic: the Redis store runs each operation as one Lua script (create with the
``max_sessions`` check, count a step, end), the memory store under one lock. A session expires after
``idle_timeout_s`` without traffic (Redis ``PEXPIRE``, refreshed by every step); 0 keeps it forever.
Values are plain strings and JSON: nothing is ever pickled.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any, Protocol

from services.common.settings import OrchestratorSettings

# Re-exported: the options were defined here before they had their own module.
from services.orchestrator.session_options import SESSION_OPTIONS as SESSION_OPTIONS
from services.orchestrator.session_options import SessionOptions

log = logging.getLogger(__name__)


class SessionStoreError(RuntimeError):
    """The store itself failed (e.g. Redis unreachable). The service maps it to UNAVAILABLE."""


class SessionLimitReached(RuntimeError):
    """Creating a session would exceed ``max_sessions``."""


class StaleStep(RuntimeError):
    """A step's ``seq`` is older than the session's last one (checked atomically with counting it, so two
    streams or calls of one session cannot step it backwards)."""

    def __init__(self, seq: int, last_seq: int) -> None:
        super().__init__(f"seq {seq} is older than the session's last seq {last_seq}")
        self.seq, self.last_seq = seq, last_seq


@dataclass(frozen=True)
class SessionRecord:
    session_id: str
    options: SessionOptions
    client_name: str = ""
    created: float = 0.0  # wall clock (time.time()), seconds
    last_seen: float = 0.0
    steps: int = 0
    fallbacks: int = 0
    dropped: int = 0
    last_seq: int = -1  # -1: no step yet
    flagged: int = 0  # steps either trigger flagged (skipped or reduced): what steering.skip_budget caps

    def to_fields(self) -> dict[str, str]:
        """Flat string fields (a Redis hash): options as JSON, numbers as decimal text."""
        return {
            "options": json.dumps(self.options.to_dict(), separators=(",", ":")),
            "client": self.client_name,
            "created": repr(float(self.created)),
            "last_seen": repr(float(self.last_seen)),
            "steps": str(int(self.steps)),
            "fallbacks": str(int(self.fallbacks)),
            "dropped": str(int(self.dropped)),
            "last_seq": str(int(self.last_seq)),
            "flagged": str(int(self.flagged)),
        }

    @classmethod
    def from_fields(cls, session_id: str, f: Mapping[str, str]) -> SessionRecord:
        return cls(
            session_id=session_id,
            options=SessionOptions.from_dict(json.loads(f.get("options", "{}"))),
            client_name=f.get("client", ""),
            created=float(f.get("created", 0.0)),
            last_seen=float(f.get("last_seen", 0.0)),
            steps=int(f.get("steps", 0)),
            fallbacks=int(f.get("fallbacks", 0)),
            dropped=int(f.get("dropped", 0)),
            last_seq=int(f.get("last_seq", -1)),
            flagged=int(f.get("flagged", 0)),
        )


class SessionStore(Protocol):
    """All methods are coroutines; implementations raise :class:`SessionStoreError` when unreachable."""

    idle_timeout_s: float

    async def create(self, record: SessionRecord, max_sessions: int) -> None:
        """Store a new session, or raise :class:`SessionLimitReached` if ``max_sessions`` are live."""

    async def get(self, session_id: str) -> SessionRecord | None: ...

    async def record_step(
        self, session_id: str, *, seq: int, fallback: bool, dropped: int, flagged: bool = False
    ) -> SessionRecord | None:
        """Atomically count one step (and ``dropped`` skipped observations, and whether a trigger flagged
        it), raise ``last_seq`` to ``seq``,
        refresh the idle timer. Returns the updated record, or None if the session is gone; raises
        :class:`StaleStep` (counting nothing) when ``seq`` is older than ``last_seq``."""

    async def end(self, session_id: str) -> SessionRecord | None:
        """Atomically remove the session and return its last state (None if unknown)."""

    async def count(self) -> int: ...

    async def ping(self) -> bool:
        """Whether the store answers (False, never an exception, when it does not)."""

    async def close(self) -> None: ...


# ------------------------------------------------------------------------------------------------ memory


class MemorySessionStore:
    """In-process store (one replica, tests). Expiry is checked lazily against ``clock``."""

    def __init__(self, idle_timeout_s: float = 600.0, clock: Callable[[], float] = time.time) -> None:
        self.idle_timeout_s = float(idle_timeout_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._items: dict[str, SessionRecord] = {}

    def _expired(self, rec: SessionRecord, now: float) -> bool:
        return self.idle_timeout_s > 0 and now - rec.last_seen > self.idle_timeout_s

    def _prune(self, now: float) -> None:
        for sid in [s for s, r in self._items.items() if self._expired(r, now)]:
            del self._items[sid]

    async def create(self, record: SessionRecord, max_sessions: int) -> None:
        with self._lock:
            now = self._clock()
            self._prune(now)
            if max_sessions > 0 and len(self._items) >= max_sessions:
                raise SessionLimitReached(
                    f"{len(self._items)} sessions are open (max_sessions={max_sessions})"
                )
            if record.session_id in self._items:
                raise SessionStoreError(f"session id {record.session_id!r} already exists")
            self._items[record.session_id] = replace(record, last_seen=now)

    async def get(self, session_id: str) -> SessionRecord | None:
        with self._lock:
            rec = self._items.get(session_id)
            if rec is not None and self._expired(rec, self._clock()):
                del self._items[session_id]
                return None
            return rec

    async def record_step(
        self, session_id: str, *, seq: int, fallback: bool, dropped: int, flagged: bool = False
    ) -> SessionRecord | None:
        with self._lock:
            now = self._clock()
            rec = self._items.get(session_id)
            if rec is None or self._expired(rec, now):
                self._items.pop(session_id, None)
                return None
            if seq < rec.last_seq:
                raise StaleStep(int(seq), rec.last_seq)
            rec = replace(
                rec,
                steps=rec.steps + 1,
                fallbacks=rec.fallbacks + int(bool(fallback)),
                dropped=rec.dropped + int(dropped),
                flagged=rec.flagged + int(bool(flagged)),
                last_seq=max(rec.last_seq, int(seq)),
                last_seen=now,
            )
            self._items[session_id] = rec
            return rec

    async def end(self, session_id: str) -> SessionRecord | None:
        with self._lock:
            rec = self._items.pop(session_id, None)
            if rec is not None and self._expired(rec, self._clock()):
                return None
            return rec

    async def count(self) -> int:
        with self._lock:
            self._prune(self._clock())
            return len(self._items)

    async def ping(self) -> bool:
        return True

    async def close(self) -> None:
        return None


# ------------------------------------------------------------------------------------------------- redis

# KEYS[1] = session hash, KEYS[2] = live-session zset (member sid, score = expiry time).
# ARGV: sid, now, ttl_ms, max_sessions, then the hash's field/value pairs.
_CREATE = """
redis.call('ZREMRANGEBYSCORE', KEYS[2], '-inf', '(' .. ARGV[2])
local maxs = tonumber(ARGV[4])
if maxs > 0 and redis.call('ZCARD', KEYS[2]) >= maxs then return 0 end
if redis.call('EXISTS', KEYS[1]) == 1 then return -1 end
redis.call('HSET', KEYS[1], unpack(ARGV, 5))
local ttl = tonumber(ARGV[3])
if ttl > 0 then
  redis.call('PEXPIRE', KEYS[1], ttl)
  redis.call('ZADD', KEYS[2], tonumber(ARGV[2]) + ttl / 1000.0, ARGV[1])
else
  redis.call('ZADD', KEYS[2], '+inf', ARGV[1])
end
return 1
"""

# ARGV: sid, now, ttl_ms, seq, fallback (0/1), dropped, flagged (0/1). A seq older than the last: {STALE, last}.
_STALE = "__stale__"
_STEP = """
if redis.call('EXISTS', KEYS[1]) == 0 then return false end
local last = tonumber(redis.call('HGET', KEYS[1], 'last_seq') or '-1')
if tonumber(ARGV[4]) < last then return {'__stale__', tostring(last)} end
redis.call('HINCRBY', KEYS[1], 'steps', 1)
redis.call('HINCRBY', KEYS[1], 'fallbacks', ARGV[5])
redis.call('HINCRBY', KEYS[1], 'dropped', ARGV[6])
redis.call('HINCRBY', KEYS[1], 'flagged', ARGV[7])
if tonumber(ARGV[4]) > last then redis.call('HSET', KEYS[1], 'last_seq', ARGV[4]) end
redis.call('HSET', KEYS[1], 'last_seen', ARGV[2])
local ttl = tonumber(ARGV[3])
if ttl > 0 then
  redis.call('PEXPIRE', KEYS[1], ttl)
  redis.call('ZADD', KEYS[2], tonumber(ARGV[2]) + ttl / 1000.0, ARGV[1])
end
return redis.call('HGETALL', KEYS[1])
"""

# ARGV: sid
_END = """
local h = redis.call('HGETALL', KEYS[1])
redis.call('DEL', KEYS[1])
redis.call('ZREM', KEYS[2], ARGV[1])
return h
"""


def _pairs(flat: list[Any]) -> dict[str, str]:
    it = iter(flat)
    return {_s(k): _s(v) for k, v in zip(it, it, strict=True)}


def _s(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


class RedisSessionStore:
    """Sessions in Redis (redis-py asyncio). Keys share one hash tag, so the scripts also run on a cluster:
    ``{<prefix>}:s:<sid>`` (a hash, TTL = idle timeout) and ``{<prefix>}:live`` (a zset for counting)."""

    def __init__(
        self,
        url: str = "redis://127.0.0.1:6379/0",
        *,
        idle_timeout_s: float = 600.0,
        prefix: str = "robocritic",
        client: Any = None,
        socket_timeout_s: float = 2.0,
        clock: Callable[[], float] = time.time,
    ) -> None:
        import redis.asyncio as aioredis  # imported here: the memory store and the client never need it

        self.idle_timeout_s = float(idle_timeout_s)
        self._clock = clock
        self._redis = client or aioredis.Redis.from_url(
            url, socket_timeout=socket_timeout_s, socket_connect_timeout=socket_timeout_s
        )
        self._owns_client = client is None
        self._tag = "{" + prefix + "}"
        self._live = f"{self._tag}:live"
        self._create = self._redis.register_script(_CREATE)
        self._step = self._redis.register_script(_STEP)
        self._end = self._redis.register_script(_END)
        from redis.exceptions import RedisError

        self._errors: tuple[type[BaseException], ...] = (RedisError, OSError)

    def _key(self, sid: str) -> str:
        return f"{self._tag}:s:{sid}"

    @property
    def _ttl_ms(self) -> int:
        return 0 if self.idle_timeout_s <= 0 else max(1, math.ceil(self.idle_timeout_s * 1000))

    async def _run(self, coro: Any) -> Any:
        try:
            return await coro
        except self._errors as exc:
            # The cause (with Redis's address) is for the server log; the client's text names only the kind.
            log.warning("session store: %s: %s", type(exc).__name__, exc)
            raise SessionStoreError(f"session store unavailable ({type(exc).__name__})") from None

    async def ping(self) -> bool:
        """Whether Redis answers (the health watcher asks every second or so)."""
        try:
            return bool(await self._redis.ping())
        except self._errors:
            return False

    async def create(self, record: SessionRecord, max_sessions: int) -> None:
        now = self._clock()
        flat: list[str] = []
        for k, v in replace(record, last_seen=now).to_fields().items():
            flat += [k, v]
        sid = record.session_id
        res = int(
            await self._run(
                self._create(
                    keys=[self._key(sid), self._live],
                    args=[sid, repr(now), self._ttl_ms, int(max_sessions), *flat],
                )
            )
        )
        if res == 0:
            raise SessionLimitReached(f"max_sessions={max_sessions} sessions are open")
        if res < 0:
            raise SessionStoreError(f"session id {sid!r} already exists")

    async def get(self, session_id: str) -> SessionRecord | None:
        h = await self._run(self._redis.hgetall(self._key(session_id)))
        return SessionRecord.from_fields(session_id, {_s(k): _s(v) for k, v in h.items()}) if h else None

    async def record_step(
        self, session_id: str, *, seq: int, fallback: bool, dropped: int, flagged: bool = False
    ) -> SessionRecord | None:
        out = await self._run(
            self._step(
                keys=[self._key(session_id), self._live],
                args=[
                    session_id,
                    repr(self._clock()),
                    self._ttl_ms,
                    int(seq),
                    int(bool(fallback)),
                    int(dropped),
                    int(bool(flagged)),
                ],
            )
        )
        if out and _s(out[0]) == _STALE:
            raise StaleStep(int(seq), int(_s(out[1])))
        return SessionRecord.from_fields(session_id, _pairs(out)) if out else None

    async def end(self, session_id: str) -> SessionRecord | None:
        out = await self._run(self._end(keys=[self._key(session_id), self._live], args=[session_id]))
        return SessionRecord.from_fields(session_id, _pairs(out)) if out else None

    async def count(self) -> int:
        now = self._clock()
        pipe = self._redis.pipeline(transaction=True)
        pipe.zremrangebyscore(self._live, "-inf", f"({now!r}")
        pipe.zcard(self._live)
        _, n = await self._run(pipe.execute())
        return int(n)

    async def close(self) -> None:
        if self._owns_client:
            try:
                await self._redis.aclose()
            except self._errors:
                pass


def make_session_store(orchestrator: OrchestratorSettings) -> SessionStore:
    """The store named by ``orchestrator.session_store`` ("memory" or "redis"), sessions expiring after
    ``orchestrator.session_idle_timeout_s``."""
    kind, idle = str(orchestrator.session_store).lower(), orchestrator.session_idle_timeout_s
    if kind == "memory":
        return MemorySessionStore(idle)
    if kind == "redis":
        return RedisSessionStore(orchestrator.redis_url, idle_timeout_s=idle)
    raise ValueError(
        f"orchestrator.session_store: unknown store {orchestrator.session_store!r} (memory or redis)"
    )
