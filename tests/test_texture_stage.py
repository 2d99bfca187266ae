"""`crossview texture` on a tiny hand-made workspace: a block on a plane, two distorted
ground cameras with frames rendered from the geometry, an orthophoto; the exports,
the bad inputs and the viewer in headless Chromium."""
from __future__ import annotations

import json
import logging
import shutil
import subprocess
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from rasterio.transform import Affine

from crossview.config import Config
from crossview.errors import InputError
from crossview.geometry.geodesy import LocalFrame
from crossview.geometry.pinhole import Intrinsics, PinholeCamera
from crossview.io.colmap import ColmapImage, write_colmap_model
from crossview.io.mesh import Mesh, write_mesh
from crossview.io.raster import Raster, write_raster
from crossview.report import StageReport
from crossview.synthetic.render import RayCaster
from crossview.workspace import Workspace
from test_texture_core import grid, look_at  # noqa: E402  (tests/ is on sys.path)

FRAME = LocalFrame(32617, (500000.0, 4400000.0, 200.0))
K = Intrinsics(120, 90, 80.0, 80.0, 59.5, 44.5, k1=-0.08, k2=0.01)


def scene():
    import trimesh

    v, f = grid(10, cell=2.0)
    v[:, :2] -= 10.0
    box = trimesh.creation.box((4.0, 4.0, 4.0))
    bv = np.asarray(box.vertices) + [0.0, 0.0, 2.0]
    return np.vstack([v, bv]), np.vstack([f, np.asarray(box.faces) + len(v)])


def colour(p: np.ndarray) -> np.ndarray:
    """A procedural albedo: 2 m checker plus 1 m height bands (so views agree exactly)."""
    c = ((np.floor((p[:, 0] + 0.5) / 2) + np.floor((p[:, 1] + 0.5) / 2) + np.floor(p[:, 2] + 0.5)) % 2) * 120 + 60
    return np.stack([c, 0.8 * c + 20, 0.6 * c + 40], axis=1)


def render(caster, cam: PinholeCamera) -> np.ndarray:
    u, v = np.meshgrid(np.arange(K.width, dtype=float), np.arange(K.height, dtype=float))
    px = np.stack([u.ravel(), v.ravel()], 1)
    d = cam.ray_directions(px)
    h = caster.cast(np.broadcast_to(cam.center, d.shape), d)
    out = np.full((len(px), 3), 230.0)
    out[h.hit] = colour(h.points[h.hit])
    return out.reshape(K.height, K.width, 3).astype(np.uint8)


def make_workspace(root: Path, *, with_ortho: bool = True, poses=None) -> Workspace:
    import cv2

    ws = Workspace(root)
    V, F = scene()
    write_mesh(ws.mesh("mesh.ply"), Mesh(V, F))
    FRAME.save(ws.mesh("offset.json"))
    caster = RayCaster(V, F)
    poses = poses or [look_at([-7.0, -7.0, 2.0], [0.0, 0.0, 1.5]), look_at([7.0, -6.0, 2.5], [0.0, 0.0, 1.0])]
    (ws.ground_inputs / "frames").mkdir(parents=True)
    images = []
    for k, pose in enumerate(poses):
        img = render(caster, PinholeCamera(K, pose))
        cv2.imwrite(str(ws.ground_inputs / "frames" / f"frame_{k + 1:06d}.png"), img[..., ::-1])
        c_utm = FRAME.local_to_utm(pose.center[None])[0]
        images.append(ColmapImage(k + 2, 1, f"frame_{k + 1:06d}.png", type(pose)(pose.R, -pose.R @ c_utm)))
    write_colmap_model(ws.registration("cameras"), {1: K}, images)
    if with_ortho:
        gsd, n = 0.5, 48
        T = Affine(gsd, 0, FRAME.origin[0] - 12, 0, -gsd, FRAME.origin[1] + 12)
        cols, rows = np.meshgrid(np.arange(n) + 0.5, np.arange(n) + 0.5)
        x, y = T @ (cols.ravel(), rows.ravel())
        o = np.stack([x - FRAME.origin[0], y - FRAME.origin[1], np.full(x.shape, 50.0)], 1)
        h = caster.cast(o, np.tile([0.0, 0, -1], (len(o), 1)))
        rgb = np.full((len(o), 3), 1.0)
        rgb[h.hit] = colour(h.points[h.hit])
        data = np.clip(rgb.T.reshape(3, n, n) * 4.0, 1, 2047).astype(np.uint16)
        write_raster(ws.satellite("ortho.tif"), Raster(data, T, "EPSG:32617", 0, ("R", "G", "B")))
    return ws


def run_texture(ws: Workspace, **over):
    from crossview.texture.stage import run

    cfg = Config()
    if over:
        cfg = cfg.model_copy(update={"texture": cfg.texture.model_copy(update=over)})
    ws.stage_dir("texture").mkdir(parents=True, exist_ok=True)
    rep = StageReport("texture")
    run(SimpleNamespace(ws=ws.without_truth(), cfg=cfg, report=rep, log=logging.getLogger("t"), executor=None))
    return rep


@pytest.fixture(scope="module")
def textured(tmp_path_factory):
    ws = make_workspace(tmp_path_factory.mktemp("tex") / "ws")
    rep = run_texture(ws)
    return ws, rep


def test_stage_outputs_and_counts(textured):
    ws, rep = textured
    c = rep.counts
    assert c["faces_seen"] > 0 and c["textured_ratio_of_seen"] >= 0.99
    assert c["faces_unseen_neutral"] == c["faces_after_split"] - c["faces_textured"]
    assert c["views_ground_used_for_visibility"] == 2 and c["views_broken"] == 0
    assert c["faces_from_ortho"] > 0                       # the plane and the block's top
    assert c["up_facing_from_ortho"] > 0.5
    assert c["seam_diff_after"] <= c["seam_diff_before"]
    mtl = ws.texture("model.mtl").read_text()
    for line in mtl.splitlines():
        if line.startswith("map_Kd"):
            assert (ws.stage_dir("texture") / line.split()[1]).exists()
    assert "mtllib model.mtl" in ws.texture("model.obj").read_text()[:200]
    assert json.loads(ws.texture("offset.json").read_text())["origin"] == list(FRAME.origin)


def test_textured_model_reproduces_a_view(textured):
    """Rendered into a third camera, the model matches the geometry's true colours."""
    from crossview.texture.export import read_obj
    from crossview.texture.render import ModelRenderer

    ws, _ = textured
    model = read_obj(ws.texture("model.obj"))
    cam = PinholeCamera(K, look_at([-6.0, -8.0, 2.2], [0.0, 0.0, 1.2]))
    img, hit, _ = ModelRenderer(model).render(cam)
    V, F = scene()
    ref = render(RayCaster(V, F), cam).reshape(-1, 3).astype(np.float32)
    err = np.abs(img[hit] - ref[hit]).mean(axis=1)
    assert hit.mean() > 0.3
    assert np.median(err) < 12.0


def test_glb_loads_in_trimesh_with_the_offset(textured):
    import trimesh

    ws, rep = textured
    scene_ = trimesh.load(ws.texture("model.glb"))
    geoms = list(scene_.geometry.values())
    assert sum(len(g.faces) for g in geoms) == rep.counts["faces_after_split"]
    assert all(g.visual.uv is not None for g in geoms)
    # the pages themselves, not the writer's 1 x 1 stand-ins
    import cv2

    pages = {cv2.imread(str(p)).shape[:2] for p in (ws.stage_dir("texture") / "textures").glob("page_*.png")}
    for g in geoms:
        tex = np.asarray(g.visual.material.baseColorTexture)
        assert tex.shape[:2] in pages
    raw = ws.texture("model.glb").read_bytes()
    jlen = int.from_bytes(raw[12:16], "little")
    doc = json.loads(raw[20:20 + jlen])
    assert doc["asset"]["extras"]["crossview_offset"]["origin"] == list(FRAME.origin)
    assert (ws.stage_dir("texture") / "viewer" / "three.min.js").exists()


def test_missing_orthophoto_is_a_clear_error(tmp_path):
    ws = make_workspace(tmp_path / "ws", with_ortho=False)
    with pytest.raises(InputError, match="orthophoto"):
        run_texture(ws)


def test_no_visible_face_and_broken_camera(tmp_path):
    # cameras looking away from the scene: nothing visible from the ground, and no ortho overlap
    away = [look_at([300.0, 300.0, 2.0], [400.0, 400.0, 2.0])]
    ws = make_workspace(tmp_path / "ws", poses=away)
    ws.satellite("ortho.tif").unlink()
    make_workspace(tmp_path / "w2")                        # a valid ortho elsewhere: move it far away
    from crossview.io.raster import read_raster

    r = read_raster(tmp_path / "w2" / "satellite" / "ortho.tif")
    far = Raster(r.data, Affine(0.5, 0, FRAME.origin[0] + 5000, 0, -0.5, FRAME.origin[1] + 5000), r.crs, 0)
    write_raster(ws.satellite("ortho.tif"), far)
    with pytest.raises(InputError, match="no face of the mesh is visible"):
        run_texture(ws)
    # a NaN pose: skipped with a count, not fatal when another camera is fine
    ws3 = make_workspace(tmp_path / "w3")
    from crossview.io.colmap import read_colmap_model

    m = read_colmap_model(ws3.registration("cameras"))
    bad = ColmapImage(99, 1, "frame_000009.png", type(m.images[0].pose)(m.images[0].pose.R, np.full(3, np.nan)))
    shutil.rmtree(ws3.registration("cameras"))
    write_colmap_model(ws3.registration("cameras"), dict(m.cameras), list(m.images) + [bad])
    rep = run_texture(ws3, glb=False)
    assert rep.counts["views_broken"] == 1 and "non-finite pose" in rep.counts["broken"][0]


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


def _devtools(url: str, timeout_s: float = 60.0) -> tuple[str, list[str], bytes]:
    """Open `url` in headless Chromium over the DevTools protocol (tornado's websocket
    client): wait until the page's #status leaves "loading", then return (state, console
    errors and exceptions, PNG screenshot)."""
    import base64
    import re
    import time

    from tornado.ioloop import IOLoop
    from tornado.websocket import websocket_connect

    proc = subprocess.Popen([_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                             "--enable-unsafe-swiftshader", "--window-size=640,480", "--remote-debugging-port=0",
                             "--user-data-dir=" + str(Path(url[7:]).parent / ".chromium"), "about:blank"],
                            stderr=subprocess.PIPE, text=True)
    try:
        ws_url = None
        t0 = time.time()
        while ws_url is None and time.time() - t0 < timeout_s:
            line = proc.stderr.readline()
            m = re.search(r"DevTools listening on (ws://\S+)", line)
            if m:
                ws_url = m.group(1)
        assert ws_url, "Chromium did not start its DevTools endpoint"

        async def session():
            conn = await websocket_connect(ws_url)
            ids = iter(range(1, 10**6))
            errors: list[str] = []

            async def call(method, params=None, session_id=None):
                mid = next(ids)
                msg = {"id": mid, "method": method, "params": params or {}}
                if session_id:
                    msg["sessionId"] = session_id
                await conn.write_message(json.dumps(msg))
                while True:
                    reply = json.loads(await conn.read_message())
                    if reply.get("method") == "Runtime.exceptionThrown":
                        errors.append(json.dumps(reply["params"]["exceptionDetails"])[:300])
                    if reply.get("method") == "Runtime.consoleAPICalled" and reply["params"]["type"] == "error":
                        errors.append(json.dumps(reply["params"]["args"])[:300])
                    if reply.get("id") == mid:
                        return reply.get("result", {})

            target = (await call("Target.createTarget", {"url": "about:blank"}))["targetId"]
            sid = (await call("Target.attachToTarget", {"targetId": target, "flatten": True}))["sessionId"]
            await call("Runtime.enable", session_id=sid)
            await call("Page.enable", session_id=sid)
            await call("Page.navigate", {"url": url}, session_id=sid)
            state = "loading"
            while state == "loading" and time.time() - t0 < timeout_s:
                r = await call("Runtime.evaluate", {"expression":
                               "(document.getElementById('status')||{dataset:{}}).dataset.state||'loading'"},
                               session_id=sid)
                state = r.get("result", {}).get("value", "loading")
                if state == "loading":
                    await call("Runtime.evaluate", {"expression": "new Promise(r => setTimeout(r, 200))",
                                                    "awaitPromise": True}, session_id=sid)
            shot = await call("Page.captureScreenshot", {"format": "png"}, session_id=sid)
            conn.close()
            return state, errors, base64.b64decode(shot.get("data", ""))

        return IOLoop.current().run_sync(session, timeout=timeout_s + 10)
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.skipif(_chromium() is None, reason="headless Chromium not installed (Debian: apt-get install chromium)")
def test_viewer_renders_in_headless_chromium(textured):
    import cv2

    ws, _ = textured
    state, errors, png = _devtools(ws.texture("viewer.html").as_uri())
    assert state == "ok", errors
    assert not errors
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    background = np.array([0xef, 0xe7, 0xdf])               # BGR of the page background
    differs = np.abs(img.astype(int) - background).sum(axis=2) > 30
    assert differs.mean() > 0.05                            # the model covers part of the view
