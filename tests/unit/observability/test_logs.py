"""JSON log lines carry the session id and seq of the task that logged them, and never a payload."""

from __future__ import annotations

import asyncio
import base64
import io
import json
import logging

import numpy as np
import pytest

from services.observability.logs import (
    MAX_MESSAGE_CHARS,
    ContextFilter,
    JsonFormatter,
    TextFormatter,
    bind,
    configure_logging,
    log_context,
)


@pytest.fixture
def capture():
    buf = io.StringIO()
    handler = logging.StreamHandler(buf)
    handler.setFormatter(JsonFormatter())
    handler.addFilter(ContextFilter())
    log = logging.getLogger("services.orchestrator.test_logs")
    log.addHandler(handler)
    log.setLevel(logging.DEBUG)
    log.propagate = False
    yield log, lambda: [json.loads(line) for line in buf.getvalue().splitlines()]
    log.removeHandler(handler)
    log.propagate = True


def test_concurrent_tasks_keep_their_own_session_and_seq(capture):
    log, lines = capture

    async def session(sid: str, n: int) -> None:
        for seq in range(n):
            bind(sid, seq)
            await asyncio.sleep(0)  # interleave with the other session
            log.info("planned")
            await asyncio.to_thread(log.debug, "in a worker thread")  # to_thread copies the context

    async def main() -> None:
        await asyncio.gather(session("alpha", 3), session("beta", 3))
        log.info("outside any session")

    asyncio.run(main())
    got = lines()
    assert len(got) == 13
    for rec in got[:-1]:
        assert rec["session_id"] in ("alpha", "beta") and isinstance(rec["seq"], int)
    for sid in ("alpha", "beta"):
        assert [r["seq"] for r in got if r["session_id"] == sid and r["msg"] == "planned"] == [0, 1, 2]
    assert got[-1]["session_id"] is None and got[-1]["seq"] is None  # asyncio.run's own task: nothing bound
    assert {"ts", "level", "logger", "msg"} <= set(got[0]) and got[0][
        "logger"
    ] == "services.orchestrator.test_logs"


def test_log_context_restores_the_outer_values(capture):
    log, lines = capture
    with log_context("outer", 1):
        with log_context("inner", 2):
            log.info("a")
        log.info("b")
    log.info("c")
    assert [(r["session_id"], r["seq"]) for r in lines()] == [("inner", 2), ("outer", 1), (None, None)]


def test_payloads_never_reach_a_line(capture):
    log, lines = capture
    image = np.zeros((64, 64, 3), np.uint8)
    png = bytes(range(256)) * 40
    b64 = base64.b64encode(png).decode()
    with log_context("s", 3):
        log.warning("frame %s raw %r", image, png)
        log.info("body %s", f'{{"a": {{"data": "{b64}"}}}}')
        log.info("data uri data:image/png;base64,%s end", b64)
        log.info("step", extra={"timings_ms": {"policy": 1.5}, "frames": image, "blob": png})
        log.info("many words " * MAX_MESSAGE_CHARS)
        log.info(f"inline data:image/jpeg;base64,{b64}")
        try:
            raise ValueError("boom")
        except ValueError:
            log.exception("failed with %d", 7)
    got = lines()
    raw = json.dumps(got)
    assert b64[:300] not in raw and "\\u0000" not in raw
    assert got[0]["msg"] == "frame <ndarray uint8 (64, 64, 3)> raw '<10240 bytes>'"
    assert got[1]["msg"] == f'body {{"a": {{"data": "<base64: {len(b64)} chars>"}}}}'
    assert got[2]["msg"] == f"data uri data:image/png;base64,<base64: {len(b64)} chars> end"
    assert got[3]["timings_ms"] == {"policy": 1.5} and got[3]["frames"] == "<ndarray uint8 (64, 64, 3)>"
    assert got[3]["blob"] == "<10240 bytes>"
    assert len(got[4]["msg"]) < MAX_MESSAGE_CHARS + 40 and got[4]["msg"].endswith("more chars>")
    assert got[5]["msg"] == f"inline <base64: {len(b64) + len('data:image/jpeg;base64,')} chars>"
    assert got[6]["msg"] == "failed with 7" and "ValueError: boom" in got[6]["exc"] and got[6]["seq"] == 3


def test_configure_logging_installs_one_handler(tmp_path):
    root = logging.getLogger()
    before = list(root.handlers)
    level = root.level
    try:
        buf = io.StringIO()
        configure_logging("DEBUG", "json", buf)
        h = configure_logging("INFO", "text", buf)  # replaces the first, keeps other handlers (pytest's)
        assert [x for x in root.handlers if getattr(x, "_robocritic", False)] == [h]
        with log_context("sid9", 4):
            logging.getLogger("services.orchestrator.x").info("hello %s", b"\x89PNG")
        assert buf.getvalue().strip().endswith("INFO services.orchestrator.x [sid9#4]: hello <4 bytes>")
        assert isinstance(h.formatter, TextFormatter)
        with pytest.raises(ValueError, match="log format must be one of"):
            configure_logging("INFO", "xml")
    finally:
        for x in list(root.handlers):
            if x not in before:
                root.removeHandler(x)
        root.setLevel(level)
