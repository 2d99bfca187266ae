"""The textured model on disk: OBJ + MTL + PNG pages, GLB, viewer.html, and a reader.

Vertices are split per patch (a vertex on a seam has one uv per patch), in the
mesh's local frame; the UTM origin of that frame goes into the GLB's
`asset.extras.crossview_offset` and into `offset.json` beside the model. Each page
is one material (OBJ) / one primitive (GLB).
"""
from __future__ import annotations

import base64
import json
import shutil
import struct
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np

from crossview.io.atomic import atomic_path, write_bytes, write_text
from crossview.texture.atlas import Patch, page_uv

VIEWER_FILES = ("three.min.js", "GLTFLoader.js", "OrbitControls.js", "LICENSE.three.txt", "VENDORED.txt")
THREE_VERSION = "0.147.0"


@dataclass(frozen=True, eq=False)
class TexturedModel:
    vertices: np.ndarray      # (n, 3) float64, local frame
    uv: np.ndarray            # (n, 2) v = 0 at the bottom
    faces: np.ndarray         # (m, 3) into vertices
    face_page: np.ndarray     # (m,) page of each face
    source_face: np.ndarray   # (m,) face of the input mesh
    pages: list               # (H, W, 3) uint8 RGB

    @cached_property
    def page_pngs(self) -> list[bytes]:
        """Each page PNG-encoded once, for the OBJ's files and the GLB alike (17 s of
        encoding for the medium city's pages when each writer did its own), on two
        threads: OpenCV's encoder releases the GIL."""
        from concurrent.futures import ThreadPoolExecutor

        if len(self.pages) < 2:
            return [_png(img) for img in self.pages]
        with ThreadPoolExecutor(2) as pool:
            return list(pool.map(_png, self.pages))


def assemble(patches: list[Patch], vertices: np.ndarray, faces: np.ndarray, pages: list[np.ndarray]
             ) -> TexturedModel:
    vs, uvs, fs, fp, src = [], [], [], [], []
    base = 0
    for p in patches:
        vs.append(vertices[p.verts])
        uvs.append(page_uv(p, pages[p.page].shape[:2]))
        fs.append(p.local_faces(faces) + base)
        fp.append(np.full(len(p.faces), p.page, np.int64))
        src.append(p.faces)
        base += len(p.verts)
    cat = lambda a, shape: np.concatenate(a) if a else np.zeros(shape)  # noqa: E731
    return TexturedModel(cat(vs, (0, 3)), cat(uvs, (0, 2)), cat(fs, (0, 3)).astype(np.int64),
                         cat(fp, (0,)).astype(np.int64), cat(src, (0,)).astype(np.int64), pages)


def _png(image: np.ndarray) -> bytes:
    import cv2

    # fast deflate: the pages are photographs, level 1 is within ~10 % of level 9 at a fraction of the time
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def write_obj(folder: Path, model: TexturedModel, stem: str = "model") -> Path:
    """stem.obj + stem.mtl + textures/page_NN.png (companions first, so the OBJ implies them)."""
    names = [f"textures/page_{k:02d}.png" for k in range(len(model.pages))]
    for name, png in zip(names, model.page_pngs):
        write_bytes(folder / name, png)
    mtl = ["# crossview texture atlas"]
    for k, name in enumerate(names):
        mtl += [f"newmtl page_{k:02d}", "Ka 1 1 1", "Kd 1 1 1", "Ks 0 0 0", "d 1", "illum 1", f"map_Kd {name}", ""]
    write_text(folder / f"{stem}.mtl", "\n".join(mtl))
    with atomic_path(folder / f"{stem}.obj") as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(f"# crossview textured model, local frame (see offset.json)\nmtllib {stem}.mtl\n")
            np.savetxt(fh, model.vertices, fmt="v %.4f %.4f %.4f")
            np.savetxt(fh, model.uv, fmt="vt %.6f %.6f")
            for k in range(len(model.pages)):
                sel = model.faces[model.face_page == k] + 1
                if not len(sel):
                    continue
                fh.write(f"usemtl page_{k:02d}\n")
                np.savetxt(fh, np.repeat(sel, 2, axis=1), fmt="f %d/%d %d/%d %d/%d")
    return folder / f"{stem}.obj"


def read_obj(path: str | Path) -> TexturedModel:
    """Read a model written by `write_obj` (v, vt, f v/vt, usemtl, map_Kd)."""
    import cv2

    path = Path(path)
    v, vt, f, fpage, mats = [], [], [], [], {}
    page = -1
    mtl_pages: dict[str, str] = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("v "):
            v.append(line[2:])
        elif line.startswith("vt "):
            vt.append(line[3:])
        elif line.startswith("f "):
            f.append(line[2:].replace("/", " "))
            fpage.append(page)
        elif line.startswith("usemtl "):
            name = line.split()[1]
            page = mats.setdefault(name, len(mats))
        elif line.startswith("mtllib "):
            cur = None
            for m in (path.parent / line.split(maxsplit=1)[1]).read_text().splitlines():
                if m.startswith("newmtl "):
                    cur = m.split()[1]
                elif m.startswith("map_Kd ") and cur:
                    mtl_pages[cur] = m.split(maxsplit=1)[1]
    V = np.loadtxt(v, ndmin=2) if v else np.zeros((0, 3))
    T = np.loadtxt(vt, ndmin=2) if vt else np.zeros((0, 2))
    F = np.loadtxt(f, dtype=np.int64, ndmin=2) if f else np.zeros((0, 6), np.int64)
    if F.size and not np.array_equal(F[:, 0::2], F[:, 1::2]):
        raise ValueError(f"{path}: expected v/vt with equal indices")
    pages = [None] * len(mats)
    for name, k in mats.items():
        img = cv2.imread(str(path.parent / mtl_pages[name]), cv2.IMREAD_COLOR)
        pages[k] = img[..., ::-1].copy()
    return TexturedModel(V, T, F[:, 0::2] - 1, np.asarray(fpage, np.int64), np.arange(len(F)), pages)


def write_glb(path: Path, model: TexturedModel, extras: dict) -> Path:
    """One primitive per page with its PNG as base colour; `extras` into asset.extras.

    trimesh re-encodes every texture with PIL's default deflate level, most of a
    minute for the medium city's eight 4096 px pages, on top of the OBJ's own PNGs.
    So trimesh lays out the GLB around a 1 x 1 stand-in image per page, coloured
    with the page number, and `_rewrite_glb` puts each page's fast PNG in its place."""
    import trimesh
    from PIL import Image

    scene = trimesh.Scene()
    pngs = {}
    for k in range(len(model.pages)):
        sel = np.flatnonzero(model.face_page == k)
        if not sel.size:
            continue
        used, inv = np.unique(model.faces[sel], return_inverse=True)
        tag = Image.new("RGB", (1, 1), (k % 256, k // 256, 0))
        tag.format = "PNG"
        mat = trimesh.visual.material.PBRMaterial(baseColorTexture=tag, metallicFactor=0.0,
                                                  roughnessFactor=1.0, doubleSided=True)
        vis = trimesh.visual.TextureVisuals(uv=model.uv[used], material=mat)
        tm = trimesh.Trimesh(model.vertices[used], inv.reshape(-1, 3), visual=vis, process=False)
        scene.add_geometry(tm, node_name=f"page_{k:02d}", geom_name=f"page_{k:02d}")
        pngs[k] = model.page_pngs[k]
    data = scene.export(file_type="glb")
    write_bytes(path, _rewrite_glb(data, extras, pngs))
    return path


def _rewrite_glb(glb: bytes, extras: dict, pngs: dict[int, bytes]) -> bytes:
    """The GLB with asset.extras set and each 1 x 1 stand-in image (red + 256 green
    is the page number) replaced by that page's PNG; buffer views re-laid out."""
    import io

    from PIL import Image

    magic, version, _ = struct.unpack_from("<4sII", glb, 0)
    jlen, jtype = struct.unpack_from("<I4s", glb, 12)
    if magic != b"glTF" or jtype != b"JSON":
        raise ValueError("not a GLB")
    doc = json.loads(glb[20:20 + jlen])
    doc.setdefault("asset", {})["extras"] = extras
    rest = glb[20 + jlen:]
    if len(rest) >= 8:
        blen, btype = struct.unpack_from("<I4s", rest, 0)
        binary = rest[8:8 + blen]
        views = doc.get("bufferViews", [])

        def view_bytes(v: dict) -> bytes:
            start = v.get("byteOffset", 0)
            return binary[start:start + v["byteLength"]]

        swap = {}
        for im in doc.get("images", []):
            px = Image.open(io.BytesIO(view_bytes(views[im["bufferView"]]))).convert("RGB")
            if px.size == (1, 1):
                r, g, _ = px.getpixel((0, 0))
                if r + 256 * g in pngs:
                    swap[im["bufferView"]] = pngs[r + 256 * g]
        parts, offset = [], 0
        for i, v in enumerate(views):
            chunk = swap[i] if i in swap else view_bytes(v)
            v["byteOffset"], v["byteLength"] = offset, len(chunk)
            chunk += b"\0" * (-len(chunk) % 4)
            parts.append(chunk)
            offset += len(chunk)
        binary = b"".join(parts)
        if doc.get("buffers"):
            doc["buffers"][0]["byteLength"] = len(binary)
        rest = struct.pack("<I4s", len(binary), btype) + binary
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    head = struct.pack("<4sII", b"glTF", version, 12 + 8 + len(js) + len(rest))
    return head + struct.pack("<I4s", len(js), b"JSON") + js + rest


def write_viewer(folder: Path, glb_name: str = "model.glb") -> Path:
    """viewer.html + viewer/ (three.js r147 classic builds, vendored) + <glb>.js (the GLB as
    base64, so the page also works from file://, where browsers block fetch)."""
    pkg = resources.files("crossview.texture") / "viewer"
    (folder / "viewer").mkdir(parents=True, exist_ok=True)
    for name in VIEWER_FILES:
        with resources.as_file(pkg / name) as src:
            shutil.copyfile(src, folder / "viewer" / name)
    glb = (folder / glb_name).read_bytes()
    write_text(folder / f"{glb_name}.js", f"window.CROSSVIEW_GLB = \"{base64.b64encode(glb).decode()}\";\n")
    html = (pkg / "viewer.html").read_text(encoding="utf-8").replace("@GLB@", glb_name)
    return write_text(folder / "viewer.html", html)
