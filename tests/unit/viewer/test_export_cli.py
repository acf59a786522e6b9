"""The static export (what a report links to), ``link_report`` for the demo, and the ``view`` command."""

from __future__ import annotations

import argparse
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from services.viewer import cli
from services.viewer.export import export_html, link_report
from tests.unit.viewer.recorded import make_record_dir

REPO = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="module")
def record_dir(tmp_path_factory):
    return make_record_dir(tmp_path_factory.mktemp("rec"))


def _links(page: Path) -> list[Path]:
    return [(page.parent / h).resolve() for h in re.findall(r'href="([^"]+)"', page.read_text())]


def test_export_writes_every_page_with_working_relative_links(record_dir, tmp_path):
    index = export_html(record_dir, tmp_path / "out")
    pages = sorted(p.relative_to(tmp_path / "out").as_posix() for p in (tmp_path / "out").rglob("*.html"))
    assert pages == [
        "episode_000000/index.html",
        "episode_000000/step_0000.html",
        "episode_000000/step_0001.html",
        "episode_000000/step_0002.html",
        "episode_000000/step_0003.html",
        "episode_000001/index.html",
        "episode_000001/step_0000.html",
        "episode_000001/step_0001.html",
        "index.html",
    ]
    for page in (tmp_path / "out").rglob("*.html"):
        links = _links(page)
        assert links and all(p.is_file() for p in links), (page, [p for p in links if not p.is_file()])
    assert 'data-episodes="2"' in index.read_text()


def test_link_report_for_the_demo(record_dir, tmp_path):
    page = link_report(tmp_path / "report", record_dir)
    assert page == tmp_path / "report" / "viewer.html"
    text = page.read_text()
    assert 'data-episodes="2"' in text and f"robocritic view {record_dir.resolve()}" in text
    assert all(p.is_file() for p in _links(page))
    step = (tmp_path / "report" / "viewer" / "episode_000000" / "step_0000.html").read_text()
    assert "data:image/jpeg;base64," in step and "data:image/png" not in step
    empty = tmp_path / "nothing-recorded"
    empty.mkdir()
    assert 'data-episodes="0"' in link_report(tmp_path / "report2", empty).read_text()


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    return p.parse_args(list(argv))


def test_view_command_export_and_bad_paths(record_dir, tmp_path, capsys):
    assert cli.run(_args(str(record_dir), "--export", str(tmp_path / "x"))) == 0
    assert (tmp_path / "x" / "index.html").is_file()
    assert cli.run(_args(str(tmp_path / "missing"))) == 2
    assert "no recorded episodes at" in capsys.readouterr().err
    assert cli.run(_args(str(record_dir), "--port", "70000")) == 2
    assert "--port must be in [0, 65535]" in capsys.readouterr().err


def test_view_command_serves_the_folder(record_dir):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code = (
        "import argparse, sys; from services.viewer import cli; p = argparse.ArgumentParser(); "
        "cli.add_arguments(p); sys.exit(cli.run(p.parse_args(sys.argv[1:])))"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(record_dir), "--port", str(port)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert f"http://127.0.0.1:{port}/viewer" in line, (
            line,
            proc.stderr.read() if proc.poll() is not None else "",
        )
        deadline = time.monotonic() + 20
        while True:
            try:
                r = httpx.get(f"http://127.0.0.1:{port}/viewer", timeout=5)
                break
            except httpx.TransportError:
                assert time.monotonic() < deadline
                time.sleep(0.1)
        assert r.status_code == 200 and 'data-episodes="2"' in r.text
        assert httpx.get(f"http://127.0.0.1:{port}/viewer/episodes/9", timeout=5).status_code == 404
    finally:
        proc.terminate()
        proc.wait(10)
