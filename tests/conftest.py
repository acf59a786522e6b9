"""Every test process runs with Serve's handle fast path, as ``robocritic serve`` does, and with Ray's token
auth off (the tests' own clusters run without it). Ray and Serve read these when they are imported, which a
test module may do at collection, so they are set here, first."""

import os

from services.common.serve_env import FAST_PATH_ENV

for _k, _v in {**FAST_PATH_ENV, "RAY_AUTH_MODE": "disabled"}.items():
    os.environ.setdefault(_k, _v)
