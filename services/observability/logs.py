"""Structured logs: one JSON object per line, stamped with the session id and step seq of the work in hand.

The context lives in :mod:`contextvars`, so it follows the asyncio task that handles an RPC (each gRPC call
runs in its own task: binding a value inside it never leaks into another call) and ``asyncio.to_thread``.
``bind(session_id=..., seq=...)`` sets it for the rest of the current task; ``log_context(...)`` sets it
for a ``with`` block. Every line has both keys (``null`` outside a session).

Nothing large reaches a log line: ``bytes``/``bytearray``/``memoryview`` and numpy arrays given as
arguments are replaced by a short description (``<12345 bytes>``, ``<ndarray uint8 (64, 64, 3)>``),
base64 runs of 256+ characters (an encoded image) by ``<base64: N chars>``, and a message is cut at
:data:`MAX_MESSAGE_CHARS`.
"""

from __future__ import annotations

import contextlib
import contextvars
import datetime as _dt
import json
import logging
import re
import sys
from collections.abc import Iterator
from typing import Any, TextIO

SESSION_ID: contextvars.ContextVar[str | None] = contextvars.ContextVar("robocritic_session_id", default=None)
SEQ: contextvars.ContextVar[int | None] = contextvars.ContextVar("robocritic_seq", default=None)

MAX_MESSAGE_CHARS = 4000
MAX_ARG_CHARS = 1000
_BASE64 = re.compile(r"(?:data:[\w/+.-]+;base64,)?[A-Za-z0-9+/]{256,}={0,2}")
# LogRecord's own attributes: anything else on a record came in through ``extra=``.
_RESERVED = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {
    "message",
    "asctime",
    "session_id",
    "seq",
}


def bind(session_id: str | None = None, seq: int | None = None) -> None:
    """Stamp the current task's later log lines with this session (and seq; None clears it)."""
    SESSION_ID.set(session_id)
    SEQ.set(None if seq is None else int(seq))


@contextlib.contextmanager
def log_context(session_id: str | None = None, seq: int | None = None) -> Iterator[None]:
    t1, t2 = SESSION_ID.set(session_id), SEQ.set(None if seq is None else int(seq))
    try:
        yield
    finally:
        SEQ.reset(t2)
        SESSION_ID.reset(t1)


def safe_value(v: Any, depth: int = 0) -> Any:
    """A log-safe stand-in for ``v``: binary payloads and arrays become a description, long text is cut,
    small dicts and lists stay structured (for JSON ``extra=`` fields)."""
    if isinstance(v, dict) and depth < 2 and len(v) <= 32:
        return {str(k)[:100]: safe_value(x, depth + 1) for k, x in v.items()}
    if isinstance(v, list | tuple) and depth < 2 and len(v) <= 32:
        return [safe_value(x, depth + 1) for x in v]
    if isinstance(v, bytes | bytearray | memoryview):
        return f"<{len(v) if not isinstance(v, memoryview) else v.nbytes} bytes>"
    if type(v).__module__ == "numpy" and hasattr(v, "shape") and hasattr(v, "dtype"):
        return f"<ndarray {v.dtype} {tuple(v.shape)}>" if getattr(v, "ndim", 0) else v.item()
    if isinstance(v, str):
        return scrub(v, MAX_ARG_CHARS)
    if v is None or isinstance(v, bool | int | float):
        return v
    return scrub(repr(v), MAX_ARG_CHARS)  # anything else is logged by its (bounded) repr


def scrub(text: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    text = _BASE64.sub(lambda m: f"<base64: {len(m.group(0))} chars>", text)
    return text if len(text) <= limit else text[:limit] + f"... <{len(text) - limit} more chars>"


def _message(record: logging.LogRecord) -> str:
    args = record.args
    try:
        if isinstance(args, dict):
            msg = str(record.msg) % {k: safe_value(v) for k, v in args.items()}
        elif args:
            msg = str(record.msg) % tuple(safe_value(a) for a in args)
        else:
            msg = str(record.msg)
    except (TypeError, ValueError):  # a bad format string must not lose the line
        msg = f"{record.msg!s} {[safe_value(a) for a in (args or ())]}"
    return scrub(msg)


class ContextFilter(logging.Filter):
    """Copies the session id and seq onto the record when it is created (use it on handlers that format
    later or on another thread, e.g. a ``QueueHandler``)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if not hasattr(record, "session_id"):
            record.session_id = SESSION_ID.get()
        if not hasattr(record, "seq"):
            record.seq = SEQ.get()
        return True


class JsonFormatter(logging.Formatter):
    """``{"ts", "level", "logger", "msg", "session_id", "seq", ...extra=, "exc"}`` on one line."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": _dt.datetime.fromtimestamp(record.created, _dt.UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname,
            "logger": record.name,
            "msg": _message(record),
            "session_id": getattr(record, "session_id", SESSION_ID.get()),
            "seq": getattr(record, "seq", SEQ.get()),
        }
        for k, v in vars(record).items():
            if k not in _RESERVED and not k.startswith("_"):
                out[k] = safe_value(v)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)  # server-side only; clients get a ref
        elif record.exc_text:
            out["exc"] = record.exc_text
        return json.dumps(out, default=str, ensure_ascii=False)


class TextFormatter(logging.Formatter):
    """Human-readable lines with the same context: ``time LEVEL logger [sid#seq]: message``."""

    def format(self, record: logging.LogRecord) -> str:
        sid, seq = getattr(record, "session_id", SESSION_ID.get()), getattr(record, "seq", SEQ.get())
        where = f" [{sid}{'' if seq is None else f'#{seq}'}]" if sid else ""
        line = f"{self.formatTime(record)} {record.levelname} {record.name}{where}: {_message(record)}"
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


FORMATS = {"json": JsonFormatter, "text": TextFormatter}


def configure_logging(
    level: str | int = "INFO", fmt: str = "json", stream: TextIO | None = None
) -> logging.Handler:
    """Install one stream handler on the root logger (replacing one installed here before, and the
    plain stream handlers ``logging.basicConfig`` added). Returns the handler."""
    if fmt not in FORMATS:
        raise ValueError(f"log format must be one of {sorted(FORMATS)}, got {fmt!r}")
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_robocritic", False) or type(h) is logging.StreamHandler:
            root.removeHandler(h)
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(FORMATS[fmt]())
    handler.addFilter(ContextFilter())
    handler._robocritic = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(level.upper() if isinstance(level, str) else level)
    return handler
