from __future__ import annotations

import numpy as np
import pytest
import trimesh

from crossview.errors import InputError
from crossview.io.mesh import Mesh, read_mesh, write_mesh


def _grid_mesh(n=12, seed=0):
    """A bumpy n x n height field in a local frame: vertices, faces, colours, uv, texture."""
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    v = np.stack([j.ravel() * 1.25 + 0.123456789, i.ravel() * 1.25 - 40.5, rng.normal(0, 2, n * n)], axis=1)
    k = (i[:-1, :-1] * n + j[:-1, :-1]).ravel()
    faces = np.concatenate([np.stack([k, k + 1, k + n + 1], 1), np.stack([k, k + n + 1, k + n], 1)])
    uv = np.stack([j.ravel() / (n - 1), 1 - i.ravel() / (n - 1)], axis=1)
    colours = rng.integers(0, 256, (n * n, 3))
    texture = rng.integers(0, 256, (32, 48, 3)).astype(np.uint8)
    return v, faces, colours, uv, texture


@pytest.mark.parametrize("suffix, tol", [(".ply", 0.0), (".obj", 1e-9), (".glb", 1e-5)])
def test_coloured_round_trip(tmp_path, suffix, tol):
    v, f, c, _, _ = _grid_mesh()
    out = write_mesh(tmp_path / f"m{suffix}", Mesh(v, f, c))
    back = read_mesh(out)
    assert np.abs(back.vertices - v).max() <= tol
    assert np.array_equal(back.faces, f)
    assert np.array_equal(back.vertex_colors, c)
    assert back.uv is None and back.texture is None
    tm = trimesh.load(out, force="mesh", process=False)
    assert tm.vertices.shape == v.shape and np.array_equal(tm.faces, f)
    assert np.array_equal(tm.visual.vertex_colors[:, :3], c)


@pytest.mark.parametrize("suffix, tol", [(".obj", 1e-9), (".glb", 1e-5), (".ply", 0.0)])
def test_textured_round_trip(tmp_path, suffix, tol):
    v, f, _, uv, tex = _grid_mesh()
    out = write_mesh(tmp_path / f"city{suffix}", Mesh(v, f, uv=uv, texture=tex))
    back = read_mesh(out)
    assert np.abs(back.vertices - v).max() <= tol and np.array_equal(back.faces, f)
    assert np.abs(back.uv - uv).max() < 1e-6
    assert np.array_equal(back.texture, tex)
    names = sorted(p.name for p in tmp_path.iterdir())
    expected = {".obj": ["city.mtl", "city.obj", "city.png"], ".glb": ["city.glb"], ".ply": ["city.ply", "city.png"]}
    assert names == expected[suffix]
    # trimesh on its own finds the texture (beside the file, or embedded)
    tm = trimesh.load(out, force="mesh", process=False)
    assert isinstance(tm.visual, trimesh.visual.TextureVisuals)
    assert np.abs(tm.visual.uv - uv).max() < 1e-6
    mat = tm.visual.material
    img = getattr(mat, "image", None) or getattr(mat, "baseColorTexture", None)
    assert np.array_equal(np.asarray(img.convert("RGB")), tex)


def test_obj_companions_follow_the_stem(tmp_path):
    v, f, _, uv, tex = _grid_mesh(4)
    write_mesh(tmp_path / "a.obj", Mesh(v, f, uv=uv, texture=tex))
    write_mesh(tmp_path / "b.obj", Mesh(v, f, uv=uv, texture=255 - tex))
    assert np.array_equal(read_mesh(tmp_path / "a.obj").texture, tex)
    assert np.array_equal(read_mesh(tmp_path / "b.obj").texture, 255 - tex)
    assert "mtllib a.mtl" in (tmp_path / "a.obj").read_text()
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]


def test_trimesh_conversion_keeps_vertex_order():
    v, f, c, _, _ = _grid_mesh(5)
    tm = Mesh(v, f, c).to_trimesh()
    assert np.array_equal(tm.vertices, v) and np.array_equal(tm.faces, f)
    m = Mesh.from_trimesh(tm)
    assert np.array_equal(m.vertex_colors, c) and m.faces.dtype == np.int64
    with pytest.raises(ValueError, match="face indices"):
        Mesh(v, f + 100)
    with pytest.raises(ValueError, match="uv"):
        Mesh(v, f, texture=np.zeros((4, 4, 3), np.uint8))


def test_bad_mesh_files(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_mesh(tmp_path / "missing.ply")
    (tmp_path / "e.obj").write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        read_mesh(tmp_path / "e.obj")
    v, f, c, _, _ = _grid_mesh()
    out = write_mesh(tmp_path / "m.glb", Mesh(v, f, c))
    out.write_bytes(out.read_bytes()[:100])
    with pytest.raises(InputError, match="not a readable mesh") as e:
        read_mesh(out)
    assert e.value.path == out
    with pytest.raises(ValueError, match="unsupported mesh format"):
        write_mesh(tmp_path / "m.stl", Mesh(v, f))
