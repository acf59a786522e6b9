import logging
import os
import sys

from services.common.serve_env import FAST_PATH_ENV, apply_serve_env, serve_env
from services.common.settings import load_settings


def test_fast_path_is_on_by_default_and_can_be_turned_off():
    assert serve_env(load_settings(environ={})) == FAST_PATH_ENV
    assert FAST_PATH_ENV["RAY_SERVE_USE_GRPC_BY_DEFAULT"] == "1"
    # The router on the caller's loop: every handle call of the orchestrator comes from one loop.
    assert FAST_PATH_ENV["RAY_SERVE_RUN_ROUTER_IN_SEPARATE_LOOP"] == "0"
    off = load_settings(environ={}, overrides={"orchestrator": {"serve_fast_path": False}})
    assert serve_env(off) == {}


def test_apply_sets_missing_variables_and_keeps_ones_already_set(monkeypatch):
    for k in FAST_PATH_ENV:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("RAY_SERVE_LOG_TO_STDERR", "1")  # an operator's choice wins
    monkeypatch.delitem(sys.modules, "ray.serve", raising=False)
    got = apply_serve_env(load_settings(environ={}))
    assert got["RAY_SERVE_LOG_TO_STDERR"] == "1" and os.environ["RAY_SERVE_LOG_TO_STDERR"] == "1"
    assert os.environ["RAY_SERVE_USE_GRPC_BY_DEFAULT"] == "1"
    assert got["RAY_SERVE_RUN_USER_CODE_IN_SEPARATE_THREAD"] == "0"


def test_apply_after_serve_was_imported_says_it_is_too_late(monkeypatch, caplog):
    for k in FAST_PATH_ENV:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setitem(sys.modules, "ray.serve", object())
    with caplog.at_level(logging.WARNING, logger="services.common.serve_env"):
        apply_serve_env(load_settings(environ={}))
    assert "imported before" in caplog.text
