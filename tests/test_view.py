"""`crossview view WS` as a user runs it: a subprocess on 127.0.0.1 that serves the
workspace's viewer and refuses every path that leaves the workspace."""
import http.client
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import run_cli

SECRET = "top secret outside the workspace"


def _start(ws: Path, *extra):
    exe = Path(sys.executable).with_name("crossview")
    proc = subprocess.Popen([str(exe), "view", str(ws), "--port", "0", *extra], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
    line = proc.stdout.readline()   # blocks until the server printed its URL (or died)
    m = re.search(r"http://127\.0\.0\.1:(\d+)/(\S*)", line)
    if m is None:
        proc.kill()
        raise AssertionError(f"no URL printed: {line!r} {proc.stderr.read()}")
    return proc, int(m.group(1)), "/" + m.group(2)


def _get(port, path, host=None, method="GET"):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        # skip_host + an explicit Host header: http.client must send the path verbatim
        conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        conn.putheader("Host", host or f"127.0.0.1:{port}")
        conn.endheaders()
        r = conn.getresponse()
        return r.status, dict(r.getheaders()), r.read()
    finally:
        conn.close()


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """One server for the module: starting a subprocess per case would cost ~0.5 s each."""
    tmp_path = tmp_path_factory.mktemp("view")
    ws = tmp_path / "ws"
    tex = ws / "texture"
    (tex / "viewer").mkdir(parents=True)
    (tex / "viewer.html").write_text("<!DOCTYPE html><title>crossview textured model</title>")
    (tex / "viewer" / "three.min.js").write_text("var THREE = {};")
    (tex / "model.glb").write_bytes(b"glTF\x02\x00\x00\x00" + bytes(12))
    (tex / "textures").mkdir()
    (tex / "textures" / "page0.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    (ws / "satellite").mkdir()
    (ws / "satellite" / "dsm.tif").write_bytes(b"II*\x00")
    (ws / "satellite" / "report.json").write_text("{}")
    (tmp_path / "secret.txt").write_text(SECRET)
    (tex / "escape.txt").symlink_to(tmp_path / "secret.txt")
    (tex / "outdir").symlink_to(tmp_path, target_is_directory=True)
    (tex / "inside.txt").symlink_to(ws / "satellite" / "report.json")
    proc, port, page = _start(ws)
    try:
        yield ws, port, page
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            out, err = proc.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
        assert proc.returncode == 0, err
        assert "Traceback" not in err


def test_serves_the_viewer_and_the_right_types(served):
    ws, port, page = served
    assert page == "/texture/viewer.html"
    status, headers, body = _get(port, page)
    assert status == 200 and b"crossview textured model" in body
    assert headers["Content-Type"].startswith("text/html")
    status, headers, _ = _get(port, "/")
    assert status == 302 and headers["Location"] == "/texture/viewer.html"
    for path, ctype in [("/texture/model.glb", "model/gltf-binary"),
                        ("/texture/viewer/three.min.js", "text/javascript"),
                        ("/texture/textures/page0.png", "image/png"), ("/satellite/report.json", "application/json"),
                        ("/satellite/dsm.tif", "image/tiff"), ("/texture/inside.txt", "application/json")]:
        status, headers, body = _get(port, path)
        assert status == 200, path
        assert headers["Content-Type"].startswith(ctype), (path, headers["Content-Type"])
    status, headers, body = _get(port, "/texture/model.glb", method="HEAD")
    size = (ws / "texture" / "model.glb").stat().st_size
    assert status == 200 and body == b"" and headers["Content-Length"] == str(size)
    assert _get(port, "/texture/nope.html")[0] == 404


@pytest.mark.parametrize("path", [
    "/../secret.txt", "/texture/../../secret.txt", "/%2e%2e/secret.txt", "/%2E%2E/secret.txt",
    "/texture/%2e%2e/%2e%2e/secret.txt", "/..%2fsecret.txt", "/texture/..%2F..%2Fsecret.txt",
    "/..%5csecret.txt", "/%252e%252e/secret.txt", "/.%2e/secret.txt",
    "//etc/passwd", "/%2fetc/passwd", "/etc/passwd", "http://127.0.0.1/../secret.txt",
    "/texture/escape.txt", "/texture/outdir/secret.txt",
    "/texture/viewer.html%00.png", "/%ff%fe",
])
def test_refuses_paths_outside_the_workspace(served, path):
    ws, port, _ = served
    status, _, body = _get(port, path)
    assert status in (403, 404), (path, status)
    assert SECRET.encode() not in body


def test_refuses_a_foreign_host_header(served):
    _, port, page = served
    assert _get(port, page, host="evil.example:80")[0] == 403


def test_index_page_and_report_fallback(tmp_path):
    ws = tmp_path / "ws"
    (ws / "mesh").mkdir(parents=True)
    (ws / "mesh" / "mesh.ply").write_bytes(b"ply\n")
    proc, port, page = _start(ws)
    try:
        assert page == "/"
        status, headers, body = _get(port, "/")
        assert status == 200 and b'href="/mesh/mesh.ply"' in body
        (ws / "evaluation").mkdir()
        (ws / "evaluation" / "report.html").write_text("<html>report</html>")
        status, headers, _ = _get(port, "/")   # chosen per request: a finished stage shows up
        assert status == 302 and headers["Location"] == "/evaluation/report.html"
    finally:
        proc.send_signal(signal.SIGINT)     # Ctrl-C
        out, err = proc.communicate(timeout=5)
    assert proc.returncode == 0 and "Traceback" not in err


def test_missing_workspace_is_one_line_exit_2(tmp_path):
    r = run_cli("view", tmp_path / "nope", "--port", "0", timeout=30)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "nope" in lines[0] and "not found" in lines[0]


def test_binds_loopback_only():
    from crossview.viewer_server import make_server
    from crossview.workspace import Workspace

    server = make_server(Workspace(Path(os.getcwd())), 0)
    try:
        assert server.server_address[0] == "127.0.0.1"
    finally:
        server.server_close()
