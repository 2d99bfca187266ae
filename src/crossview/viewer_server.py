"""`crossview view WS`: serve one workspace's viewer over HTTP on 127.0.0.1.

Local only, read only, and only files that resolve inside the workspace: the server binds
the loopback address (never 0.0.0.0), answers GET/HEAD, refuses `..` segments in any
encoding, backslashes and NUL bytes (403), refuses files whose real path (symlinks
followed) leaves the workspace (403), and checks the Host header so a web page cannot
reach it by DNS rebinding. `/` redirects to the start page, chosen per request:
texture/viewer.html, else evaluation/report.html, else a generated index of the stage
folders, so a viewer left running picks up a stage that finishes later.
"""
from __future__ import annotations

import html
import logging
import mimetypes
import shutil
import signal
import sys
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import quote, unquote, urlsplit

from crossview.errors import InputError
from crossview.workspace import STAGE_DIRS, Workspace

log = logging.getLogger("crossview.view")

HOST = "127.0.0.1"
START_PAGES = ("texture/viewer.html", "evaluation/report.html")
INDEX_MAX_FILES = 300

# Explicit types for what a workspace holds; mimetypes' table differs between systems
# (.glb and .js especially), and a wrong type breaks the viewer under nosniff.
MIME = {
    ".html": "text/html; charset=utf-8", ".htm": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8", ".mjs": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8", ".json": "application/json",
    ".glb": "model/gltf-binary", ".gltf": "model/gltf+json",
    ".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".svg": "image/svg+xml",
    ".tif": "image/tiff", ".tiff": "image/tiff",
    ".obj": "text/plain; charset=utf-8", ".mtl": "text/plain; charset=utf-8",
    ".txt": "text/plain; charset=utf-8", ".yaml": "text/plain; charset=utf-8",
    ".csv": "text/csv; charset=utf-8", ".tum": "text/plain; charset=utf-8",
    ".mp4": "video/mp4", ".ply": "application/octet-stream", ".las": "application/octet-stream",
}


def content_type(path: Path) -> str:
    ext = path.suffix.lower()
    if ext in MIME:
        return MIME[ext]
    guess, _ = mimetypes.guess_type(path.name)
    return guess or "application/octet-stream"


def start_page(ws: Workspace) -> str | None:
    """The page `/` opens: the textured model, else the evaluation report, else None (index)."""
    return next((p for p in START_PAGES if (ws.root / p).is_file()), None)


def resolve_request(ws: Workspace, raw_path: str) -> tuple[HTTPStatus, Path | None]:
    """Map a request path to a file inside the workspace, or the status that refuses it."""
    path = urlsplit(raw_path).path
    text = unquote(path, errors="strict")
    if not text.startswith("/") or "\\" in text or "\x00" in text:
        return HTTPStatus.FORBIDDEN, None
    parts = [p for p in text.split("/") if p not in ("", ".")]
    if any(p == ".." for p in parts):
        return HTTPStatus.FORBIDDEN, None
    try:
        real = ws.root.joinpath(*parts).resolve(strict=True)
    except (OSError, RuntimeError, ValueError):   # missing, symlink loop, bad name
        return HTTPStatus.NOT_FOUND, None
    if not ws.contains(real):
        return HTTPStatus.FORBIDDEN, None
    if not real.is_file():
        return HTTPStatus.NOT_FOUND, None
    return HTTPStatus.OK, real


def index_page(ws: Workspace) -> bytes:
    """A small page linking what the workspace holds, for a workspace without a viewer yet."""
    rows = []
    for name in ["inputs", *dict.fromkeys(STAGE_DIRS.values())]:
        d = ws.root / name
        if not d.is_dir():
            continue
        files = sorted(p for p in d.rglob("*") if p.is_file() and ws.contains(p))
        items = "".join(
            f'<li><a href="/{quote(p.relative_to(ws.root).as_posix())}">'
            f"{html.escape(p.relative_to(d).as_posix())}</a> ({p.stat().st_size:,} B)</li>"
            for p in files[:INDEX_MAX_FILES])
        more = f"<li>... {len(files) - INDEX_MAX_FILES} more</li>" if len(files) > INDEX_MAX_FILES else ""
        rows.append(f"<h2>{html.escape(name)}/</h2><ul>{items or '<li>(empty)</li>'}{more}</ul>")
    body = "".join(rows) or "<p>Nothing built yet: run <code>crossview run WS</code>.</p>"
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>crossview: '
            f"{html.escape(ws.root.name)}</title></head><body><h1>crossview workspace "
            f"{html.escape(str(ws.root))}</h1><p>No texture/viewer.html or evaluation/report.html "
            f"yet.</p>{body}</body></html>").encode("utf-8")


class ViewerHandler(BaseHTTPRequestHandler):
    server_version = "crossview-view"
    sys_version = ""
    ws: Workspace          # set on the subclass made by make_server
    allowed_hosts: set[str] = set()

    def log_message(self, format, *args):  # noqa: A002 - signature from BaseHTTPRequestHandler
        log.debug("%s %s", self.address_string(), format % args)

    def _send(self, status: HTTPStatus, body: bytes = b"", ctype: str = "text/plain; charset=utf-8",
              extra: dict[str, str] | None = None, head: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Cache-Control", "no-store")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if not head:
            self.wfile.write(body)

    def _refuse(self, status: HTTPStatus, head: bool) -> None:
        self._send(status, f"{status.value} {status.phrase}\n".encode(), head=head)

    def _serve(self, head: bool) -> None:
        if self.headers.get("Host", "").lower() not in self.allowed_hosts:
            return self._refuse(HTTPStatus.FORBIDDEN, head)
        if urlsplit(self.path).path in ("", "/"):
            page = start_page(self.ws)
            if page is not None:
                return self._send(HTTPStatus.FOUND, extra={"Location": "/" + page}, head=head)
            return self._send(HTTPStatus.OK, index_page(self.ws), "text/html; charset=utf-8", head=head)
        try:
            status, real = resolve_request(self.ws, self.path)
        except UnicodeDecodeError:
            status, real = HTTPStatus.NOT_FOUND, None
        if real is None:
            return self._refuse(status, head)
        try:
            f = real.open("rb")
        except OSError:
            return self._refuse(HTTPStatus.NOT_FOUND, head)
        with f:
            size = real.stat().st_size
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", content_type(real))
            self.send_header("Content-Length", str(size))
            self.send_header("X-Content-Type-Options", "nosniff")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            if not head:
                shutil.copyfileobj(f, self.wfile)

    def do_GET(self):  # noqa: N802 - http.server naming
        self._serve(head=False)

    def do_HEAD(self):  # noqa: N802
        self._serve(head=True)


def make_server(ws: Workspace, port: int) -> ThreadingHTTPServer:
    """Bind 127.0.0.1:port (0 = any free port); InputError when the port is taken."""
    handler = type("BoundViewerHandler", (ViewerHandler,), {"ws": ws})
    try:
        server = ThreadingHTTPServer((HOST, port), handler)
    except OSError as err:
        raise InputError(f"cannot listen on {HOST}:{port} ({err.strerror}); "
                         f"try --port 0 for any free port") from None
    server.daemon_threads = True
    bound = server.server_address[1]
    handler.allowed_hosts = {f"{HOST}:{bound}", f"localhost:{bound}"}
    return server


def main(args) -> int:
    ws = Workspace(args.workspace)
    if not ws.root.is_dir():
        raise InputError("workspace folder not found", args.workspace)
    server = make_server(ws, args.port)
    page = start_page(ws)
    url = f"http://{HOST}:{server.server_address[1]}/{page or ''}"
    print(f"serving {ws.root} at {url} (Ctrl-C stops)", flush=True)
    if getattr(args, "open", False):
        import webbrowser

        threading.Thread(target=webbrowser.open, args=(url,), daemon=True).start()

    def _stop(signum, frame):
        raise KeyboardInterrupt

    # SIGINT too: a process started in the background by a shell without job control
    # inherits SIGINT ignored, and Python then never raises KeyboardInterrupt
    previous = {s: signal.signal(s, _stop) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        server.serve_forever(poll_interval=0.25)
    except KeyboardInterrupt:
        print("stopped", file=sys.stderr, flush=True)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        server.server_close()
    return 0
