"""What keeps a serving process from starting (services/startup.py): one line, before any model loads."""

from __future__ import annotations

import socket

import pytest

from services.common.net import is_loopback
from services.startup import startup_problem, taken_port
from tests.unit.orchestrator.fakes import settings


def with_(orch=None, http=None):
    s = settings(**(orch or {}))
    if http:
        s = s.model_copy(update={"http": s.http.model_copy(update=http)})
    return s


@pytest.mark.parametrize(
    "host,loop",
    [
        ("127.0.0.1", True),
        ("127.1.2.3", True),
        ("localhost", True),
        ("::1", True),
        ("[::1]", True),
        ("0.0.0.0", False),
        ("::", False),
        ("10.0.0.5", False),
        ("robocritic.example", False),
    ],
)
def test_loopback_hosts(host, loop):
    assert is_loopback(host) is loop


def test_every_interface_without_a_token_refuses_to_start_unless_insecure():
    msg = startup_problem(with_({"host": "0.0.0.0"}), "embedded")
    assert msg and msg.startswith("orchestrator.host") and "auth_token" in msg and "insecure" in msg
    assert startup_problem(with_({"host": "0.0.0.0", "auth_token": "t"}), "embedded") is None
    assert startup_problem(with_({"host": "0.0.0.0", "insecure": True}), "embedded") is None
    rest = with_({"host": "127.0.0.1"}, {"host": "0.0.0.0"})
    assert startup_problem(rest, "embedded").startswith("http.host")
    assert startup_problem(rest, "ray").startswith("http.host")
    assert startup_problem(rest, "join") is None  # a joined cluster's REST is the cluster's
    assert startup_problem(with_(http={"host": "0.0.0.0", "auth_token": "t"}), "embedded") is None
    assert startup_problem(with_(http={"host": "0.0.0.0", "insecure": True}), "embedded") is None


def test_tls_half_configured_or_unreadable(tmp_path):
    assert (
        startup_problem(with_({"tls_cert": "/x.pem"}), "join")
        == "orchestrator.tls_key: TLS needs both tls_cert and tls_key"
    )
    assert startup_problem(with_({"tls_key": "/x.key"}), "join").startswith("orchestrator.tls_cert:")
    key = tmp_path / "k.pem"
    key.write_text("k")
    msg = startup_problem(with_({"tls_cert": str(tmp_path / "missing.pem"), "tls_key": str(key)}), "join")
    assert msg.startswith("orchestrator.tls_cert: cannot read")


def test_a_taken_port_is_named():
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        assert (
            taken_port(with_({"grpc_port": port}), "join")
            == f"orchestrator.grpc_port: 127.0.0.1:{port} is already in use"
        )
        assert (
            taken_port(with_(http={"port": port}), "embedded")
            == f"http.port: 127.0.0.1:{port} is already in use"
        )
        assert taken_port(with_(http={"port": port}), "join") is None
    assert taken_port(with_(http={"port": 0}), "embedded") is None  # port 0: the OS picks


def test_a_trigger_model_that_does_not_load_stops_the_server_before_any_model_loads(tmp_path):
    s = settings()
    bad = tmp_path / "trigger.json"
    bad.write_text('{"features": ["spread"]}')
    for path in (bad, tmp_path / "missing.json"):
        st = s.steering.model_copy(update={"skip_model": str(path)})
        problem = startup_problem(s.model_copy(update={"steering": st}), "embedded")
        assert problem is not None and problem.startswith("steering.skip_model") and "\n" not in problem
    committed = s.steering.model_copy(update={"skip_model": "services/assets/trigger.json"})
    assert startup_problem(s.model_copy(update={"steering": committed}), "embedded") is None
