"""Every test process runs with Serve's handle fast path, as ``robocritic serve`` does: Serve reads it when
it is imported, which a test module may do at collection, so it is set here, first."""

import os

from services.common.serve_env import FAST_PATH_ENV

for _k, _v in FAST_PATH_ENV.items():
    os.environ.setdefault(_k, _v)
