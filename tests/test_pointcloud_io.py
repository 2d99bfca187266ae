from __future__ import annotations

import shutil

import laspy
import numpy as np
import pyproj
import pytest
import trimesh

from crossview.errors import InputError
from crossview.geometry.transforms import Sim3, rotation_from_axis_angle
from crossview.io.pointcloud import (SOURCE_GROUND, SOURCE_SATELLITE, PointCloud, Visibility, read_las,
                                     read_las_crs, read_ply, vis_path, write_las, write_ply)


def _cloud(n=400, seed=0) -> PointCloud:
    rng = np.random.default_rng(seed)
    xyz = rng.random((n, 3)) * [300, 200, 40] + [328000.1234, 4429000.5678, 210.0]
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    vis = Visibility.from_lists([rng.choice(70000, rng.integers(0, 6), replace=False).tolist() for _ in range(n)])
    source = np.where(np.arange(n) < n // 2, SOURCE_SATELLITE, SOURCE_GROUND)
    return PointCloud(xyz, rng.integers(0, 256, (n, 3)), normals, source, vis)


def _same_vis(a: Visibility, b: Visibility) -> bool:
    return np.array_equal(a.offsets, b.offsets) and np.array_equal(a.ids, b.ids)


def test_visibility_csr():
    v = Visibility.from_lists([[3, 1], [], [7], [2, 5, 9]])
    assert len(v) == 4 and v.counts.tolist() == [2, 0, 1, 3]
    assert v.views_of(3).tolist() == [2, 5, 9] and v.views_of(1).size == 0
    assert v.offsets.dtype == np.int64 and v.ids.dtype == np.int32
    s = v.subset(np.array([3, 0, 1]))
    assert [s.views_of(i).tolist() for i in range(3)] == [[2, 5, 9], [3, 1], []]
    m = v.subset(np.array([True, False, False, True]))
    assert [m.views_of(i).tolist() for i in range(2)] == [[3, 1], [2, 5, 9]]
    with pytest.raises(ValueError):
        Visibility(np.array([0, 3]), np.array([1, 2], np.int32))


def test_cloud_subset_concat_transform():
    c = _cloud(50)
    mask = np.arange(50) % 4 == 0
    s = c.subset(mask)
    assert len(s) == 13 and np.array_equal(s.xyz, c.xyz[mask]) and np.array_equal(s.rgb, c.rgb[mask])
    assert all(np.array_equal(s.visibility.views_of(i), c.visibility.views_of(4 * i)) for i in range(13))
    cc = c.concat([s, s])
    assert len(cc) == 76 and np.array_equal(cc.source[50:63], s.source)
    assert np.array_equal(cc.visibility.views_of(50 + 13 + 2), c.visibility.views_of(8))  # ids kept as they are
    with pytest.raises(ValueError, match="rgb"):
        c.concat([PointCloud(s.xyz)])
    sim = Sim3(rotation_from_axis_angle([0.1, -0.3, 0.7]), [5.0, -2.0, 1.0], 1.7)
    t = c.transformed(sim)
    assert np.allclose(t.xyz, 1.7 * c.xyz @ sim.R.T + sim.t)
    assert t.normals.dtype == np.float32 and np.allclose(t.normals, c.normals @ sim.R.T, atol=1e-6)
    assert t.visibility is c.visibility and np.array_equal(t.rgb, c.rgb)


@pytest.mark.parametrize("name", ["cloud.las", "cloud.laz"])
def test_las_round_trip(tmp_path, name):
    c = _cloud()
    wkt = pyproj.CRS.from_epsg(32617).to_wkt()
    out = write_las(tmp_path / name, c, crs_wkt=wkt)
    assert vis_path(out).name == "cloud.vis.npz" and vis_path(out).exists()
    back = read_las(out)
    assert len(back) == len(c)
    assert np.abs(back.xyz - c.xyz).max() <= 0.0005 + 1e-9
    assert np.array_equal(back.rgb, c.rgb)
    assert np.array_equal(back.normals, c.normals) and back.normals.dtype == np.float32
    assert np.array_equal(back.source, c.source)
    assert _same_vis(back.visibility, c.visibility)
    assert pyproj.CRS.from_wkt(read_las_crs(out)).to_epsg() == 32617
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([name, "cloud.vis.npz"])


@pytest.mark.parametrize("name", ["cloud.las", "cloud.laz"])
def test_laspy_sees_what_we_wrote(tmp_path, name):
    c = _cloud()
    write_las(tmp_path / name, c, crs_wkt="EPSG:32617", scale=0.01)
    las = laspy.read(tmp_path / name)
    assert las.header.point_format.id == 7 and las.header.version.minor == 4
    assert las.header.are_points_compressed == name.endswith(".laz")
    assert set(las.point_format.extra_dimension_names) == {"source", "normal_x", "normal_y", "normal_z", "n_views"}
    assert np.array_equal(las.header.offsets, np.floor(c.xyz.min(axis=0)))
    assert np.allclose(las.header.scales, 0.01)
    x = np.asarray(las.X) * 0.01 + las.header.offsets[0]
    assert np.abs(x - c.xyz[:, 0]).max() <= 0.005 + 1e-9
    assert np.array_equal(np.asarray(las.red), c.rgb[:, 0].astype(np.uint16) * 257)
    assert np.array_equal(np.asarray(las.n_views), c.visibility.counts)
    assert np.array_equal(np.asarray(las.source), c.source)
    assert np.asarray(las.normal_y).dtype == np.float32
    assert las.header.parse_crs().to_epsg() == 32617


def test_las_without_optional_attributes(tmp_path):
    c = PointCloud(_cloud(20).xyz)
    out = write_las(tmp_path / "bare.las", c, offset=(328000.0, 4429000.0, 0.0))
    assert laspy.read(out).header.point_format.id == 6
    back = read_las(out)
    assert back.rgb is None and back.normals is None and back.source is None and back.visibility is None
    assert np.abs(back.xyz - c.xyz).max() <= 0.0005 + 1e-9
    assert read_las_crs(out) is None


def test_stale_visibility_side_files(tmp_path):
    out = tmp_path / "c.las"
    write_las(out, _cloud(30))
    old_side = tmp_path / "old.npz"
    shutil.copy(vis_path(out), old_side)
    # Same point count, another write: the link token tells them apart.
    write_las(out, _cloud(30, seed=1))
    shutil.copy(old_side, vis_path(out))
    with pytest.raises(InputError, match="another write"):
        read_las(out)
    # Different point count.
    write_las(out, _cloud(31))
    shutil.copy(old_side, vis_path(out))
    with pytest.raises(InputError, match="30 points, the LAS has 31") as e:
        read_las(out)
    assert e.value.path == vis_path(out)
    # Writing without visibility removes the side file instead of leaving a stale one.
    write_las(out, PointCloud(_cloud(31).xyz))
    assert not vis_path(out).exists() and read_las(out).visibility is None


def test_broken_las_files_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_las(tmp_path / "missing.las")
    for name in ("c.las", "c.laz"):
        out = write_las(tmp_path / name, _cloud())
        blob = out.read_bytes()
        out.write_bytes(blob[: len(blob) // 2])
        with pytest.raises(InputError) as e:
            read_las(out)
        assert e.value.path == out and "\n" not in str(e.value)
    (tmp_path / "z.las").write_bytes(b"")
    with pytest.raises(InputError):
        read_las(tmp_path / "z.las")


def test_ply_round_trip_and_trimesh_reads_it(tmp_path):
    c = _cloud()
    out = write_ply(tmp_path / "c.ply", c)
    assert out.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    back = read_ply(out)
    assert np.array_equal(back.xyz, c.xyz) and np.array_equal(back.rgb, c.rgb)
    assert np.array_equal(back.normals, c.normals) and np.array_equal(back.source, c.source)
    assert back.visibility is None
    tm = trimesh.load(out)
    assert isinstance(tm, trimesh.PointCloud)
    assert np.array_equal(tm.vertices, c.xyz) and np.array_equal(tm.colors[:, :3], c.rgb)
    bare = read_ply(write_ply(tmp_path / "bare.ply", PointCloud(c.xyz[:5])))
    assert bare.rgb is None and bare.normals is None and np.array_equal(bare.xyz, c.xyz[:5])


def test_read_ply_of_other_writers(tmp_path):
    # ascii with float colours and a face element after the vertices
    (tmp_path / "a.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
        "property float red\nproperty float green\nproperty float blue\n"
        "element face 0\nproperty list uchar int vertex_indices\nend_header\n"
        "1 2 3 1.0 0.0 0.5\n4 5 6 0 1 0\n")
    a = read_ply(tmp_path / "a.ply")
    assert np.array_equal(a.xyz, [[1, 2, 3], [4, 5, 6]]) and a.rgb.tolist() == [[255, 0, 128], [0, 255, 0]]
    # big-endian float32, as some tools write
    rec = np.array([(1.5, 2.5, 3.5)], dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4")])
    head = b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    (tmp_path / "b.ply").write_bytes(head + rec.tobytes())
    assert read_ply(tmp_path / "b.ply").xyz.tolist() == [[1.5, 2.5, 3.5]]


def test_broken_ply_files_are_input_errors(tmp_path):
    out = write_ply(tmp_path / "c.ply", _cloud())
    blob = out.read_bytes()
    out.write_bytes(blob[:-7])
    with pytest.raises(InputError, match="truncated"):
        read_ply(out)
    (tmp_path / "n.ply").write_bytes(b"not a ply")
    with pytest.raises(InputError, match="magic"):
        read_ply(tmp_path / "n.ply")
    (tmp_path / "h.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n")
    with pytest.raises(InputError, match="header"):
        read_ply(tmp_path / "h.ply")
    with pytest.raises(InputError, match="no such file"):
        read_ply(tmp_path / "missing.ply")
