"""Every test process runs with Serve's handle fast path, as ``robocritic serve`` does, and with Ray's token
auth off (the tests' own clusters run without it). Ray and Serve read these when they are imported, which a
test module may do at collection, so they are set here, first.

Except the router-on-the-caller's-loop knob: tests drive handles from plain functions, one ``asyncio.run``
per call, and a handle with its router on the caller's loop works from one running loop only. What
``robocritic serve`` runs with it is tested through that command (tests/integration/test_loadtest.py's
Ray Serve stack: its ``apply_serve_env`` sets the knob, since this process leaves it unset)."""

import os

from services.common.serve_env import FAST_PATH_ENV, ROUTER_LOOP_VAR

for _k, _v in {**FAST_PATH_ENV, "RAY_AUTH_MODE": "disabled"}.items():
    if _k != ROUTER_LOOP_VAR:
        os.environ.setdefault(_k, _v)
