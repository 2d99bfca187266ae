"""Triangle meshes: the in-memory type and PLY / OBJ / GLB files through trimesh.

UV convention (OBJ's and trimesh's): (u, v) in [0, 1] with v = 0 at the *bottom*
row of the texture, while `texture[0]` is its top row, as images are stored.
trimesh flips v for glTF on the way in and out, so `uv` means the same for every format.

Formats. PLY is written here rather than by trimesh because trimesh stores
vertices as float32; ours are float64 in the local frame and should survive
exactly. PLY and OBJ keep a texture as `<stem>.png` beside the mesh (OBJ adds
`<stem>.mtl`); each companion is written atomically before the mesh itself, so
a mesh file under its final name always has its companions. GLB embeds the
texture and stores float32 vertices (the glTF format has no doubles) with the
axes as given: crossview's local frame is z-up, glTF viewers assume y-up.
A mesh has one visual in trimesh, so OBJ and GLB keep the texture and drop
vertex colours when a mesh has both; a PLY file keeps both, but `read_mesh`
(through trimesh) returns the texture only.
"""
from __future__ import annotations

import io
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crossview.errors import InputError
from crossview.io.atomic import atomic_path, write_bytes, write_text


@dataclass(frozen=True, eq=False)
class Mesh:
    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None

    def __post_init__(self):
        v = np.ascontiguousarray(self.vertices, np.float64).reshape(-1, 3)
        f = np.ascontiguousarray(self.faces, np.int64).reshape(-1, 3)
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"face indices outside 0..{len(v) - 1}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        for name, dtype, shape in (("vertex_colors", np.uint8, (len(v), 3)), ("uv", np.float64, (len(v), 2))):
            a = getattr(self, name)
            if a is None:
                continue
            a = np.asarray(a)
            if a.shape != shape:
                raise ValueError(f"{name} has shape {a.shape}, expected {shape}")
            object.__setattr__(self, name, np.ascontiguousarray(a, dtype))
        if self.texture is not None:
            t = np.asarray(self.texture)
            if t.ndim != 3 or t.shape[2] != 3:
                raise ValueError(f"texture must be (H, W, 3), got {t.shape}")
            if self.uv is None:
                raise ValueError("a texture needs uv coordinates")
            object.__setattr__(self, "texture", np.ascontiguousarray(t, np.uint8))

    def to_trimesh(self):
        """A trimesh.Trimesh with the same vertex order (process=False); texture wins over colours."""
        import trimesh
        from PIL import Image

        visual = None
        if self.uv is not None:
            material = None
            if self.texture is not None:
                # White diffuse: viewers multiply the texture by Kd, and trimesh's default is grey.
                material = trimesh.visual.material.SimpleMaterial(
                    image=Image.fromarray(self.texture), diffuse=(255, 255, 255, 255),
                    ambient=(255, 255, 255, 255), specular=(0, 0, 0, 255))
            visual = trimesh.visual.TextureVisuals(uv=self.uv, material=material)
        elif self.vertex_colors is not None:
            rgba = np.concatenate([self.vertex_colors, np.full((len(self.vertices), 1), 255, np.uint8)], axis=1)
            visual = trimesh.visual.ColorVisuals(vertex_colors=rgba)
        return trimesh.Trimesh(self.vertices, self.faces, visual=visual, process=False)

    @classmethod
    def from_trimesh(cls, tm) -> "Mesh":
        import trimesh

        colors = uv = texture = None
        vis = tm.visual
        if isinstance(vis, trimesh.visual.TextureVisuals):
            if vis.uv is not None and len(vis.uv) == len(tm.vertices):
                uv = np.asarray(vis.uv, np.float64)
            mat = vis.material
            img = getattr(mat, "image", None)
            if img is None:
                img = getattr(mat, "baseColorTexture", None)
            if img is not None and uv is not None:
                texture = np.asarray(img.convert("RGB"))
        elif isinstance(vis, trimesh.visual.ColorVisuals) and vis.kind in ("vertex", "face"):
            colors = np.asarray(vis.vertex_colors)[:, :3]
        return cls(np.asarray(tm.vertices), np.asarray(tm.faces), colors, uv, texture)


def _companion_name(path: Path) -> str:
    # The stem goes into OBJ/MTL/PLY text where whitespace separates tokens.
    return re.sub(r"[^\w.-]", "_", path.stem) or "texture"


def _png_bytes(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


def write_mesh(path: str | Path, mesh: Mesh) -> Path:
    """Write by suffix: .ply (binary), .obj (+ .mtl and .png when textured), .glb."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".ply":
        return _write_ply(path, mesh)
    if suffix == ".obj":
        return _write_obj(path, mesh)
    if suffix == ".glb":
        return write_bytes(path, mesh.to_trimesh().export(file_type="glb"))
    raise ValueError(f"unsupported mesh format {path.suffix!r} (use .ply, .obj or .glb)")


def _write_ply(path: Path, mesh: Mesh) -> Path:
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    props = ["property double x", "property double y", "property double z"]
    if mesh.vertex_colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        props += ["property uchar red", "property uchar green", "property uchar blue"]
    if mesh.uv is not None:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
        props += ["property float texture_u", "property float texture_v"]
    vert = np.empty(len(mesh.vertices), dtype=fields)
    vert["x"], vert["y"], vert["z"] = mesh.vertices.T
    if mesh.vertex_colors is not None:
        vert["red"], vert["green"], vert["blue"] = mesh.vertex_colors.T
    if mesh.uv is not None:
        vert["texture_u"], vert["texture_v"] = mesh.uv.T
    face = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face["n"] = 3
    face["v"] = mesh.faces
    header = ["ply", "format binary_little_endian 1.0", "comment crossview mesh"]
    if mesh.texture is not None:
        tex_name = _companion_name(path) + ".png"
        write_bytes(path.with_name(tex_name), _png_bytes(mesh.texture))
        header.append(f"comment TextureFile {tex_name}")
    header += [f"element vertex {len(vert)}", *props, f"element face {len(face)}",
               "property list uchar int vertex_indices", "end_header"]
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            f.write(vert.tobytes())
            f.write(face.tobytes())
    return path


def _write_obj(path: Path, mesh: Mesh) -> Path:
    from trimesh.exchange.obj import export_obj

    tm = mesh.to_trimesh()
    name = _companion_name(path)
    if mesh.texture is not None:
        # trimesh names the image after the material; the stem keeps meshes sharing a folder apart.
        tm.visual.material.name = name
    # 10 decimals: sub-nanometre in a metric local frame, so float64 survives to ~1e-10 m.
    text, files = export_obj(tm, include_normals=False, return_texture=True, mtl_name=f"{name}.mtl", digits=10)
    for fname, data in files.items():
        write_bytes(path.with_name(fname), data)
    return write_text(path, text)


def read_mesh(path: str | Path) -> Mesh:
    """Any format trimesh reads; scenes are concatenated into one mesh."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise InputError("not a readable mesh (no such file)", path)
    if path.stat().st_size == 0:
        raise InputError("not a readable mesh (empty file)", path)
    try:
        tm = trimesh.load(path, force="mesh", process=False)
    # trimesh's loaders raise whatever their parser trips over (ValueError, KeyError,
    # IndexError, struct.error, ...), so anything here means the file is bad.
    except Exception as e:  # noqa: BLE001
        text = str(e).strip().splitlines()
        raise InputError(f"not a readable mesh ({text[0] if text else type(e).__name__})", path) from e
    if not isinstance(tm, trimesh.Trimesh):
        raise InputError(f"not a readable mesh (trimesh gave a {type(tm).__name__})", path)
    return Mesh.from_trimesh(tm)
