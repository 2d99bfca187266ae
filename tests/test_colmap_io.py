"""COLMAP model I/O: exact round trip, and pycolmap reading our files directly."""
from dataclasses import astuple

import numpy as np
import pycolmap
import pytest

from crossview.errors import InputError
from crossview.geometry.pinhole import Intrinsics, PinholeCamera
from crossview.geometry.transforms import SE3, rotation_from_axis_angle
from crossview.io.colmap import NO_POINT, ColmapImage, PointTracks, read_colmap_model, write_colmap_model


def _model(seed=0):
    rng = np.random.default_rng(seed)
    cameras = {
        3: Intrinsics(1280, 960, 610.0, 612.5, 641.3, 478.9, k1=-0.28, k2=0.075, p1=8e-4, p2=-5e-4),
        8: Intrinsics(640, 480, 500.0, 500.0, 319.5, 239.5),
    }
    images = []
    for i, (iid, cid) in enumerate([(1, 3), (2, 3), (5, 8)]):
        pose = SE3.from_Rt(rotation_from_axis_angle(rng.normal(size=3) * 0.3), rng.normal(size=3))
        kp = rng.uniform(0, 600, (10 + i, 2))
        images.append(ColmapImage(iid, cid, f"frames/{iid:04d}.jpg", pose, kp))
    n = 6
    # Point j is seen by keypoint j of images 1 and 2, and keypoint j + 1 of image 5.
    tracks = [np.array([[1, j], [2, j], [5, j + 1]]) for j in range(n)]
    points = PointTracks(xyz=rng.normal(size=(n, 3)) * 10, rgb=rng.integers(0, 256, (n, 3)),
                         error=rng.uniform(0.1, 2, n), tracks=tracks, ids=np.arange(n) * 7 + 11)
    return cameras, images, points


def test_round_trip_exact(tmp_path):
    cameras, images, points = _model()
    folder = write_colmap_model(tmp_path / "sparse" / "0", cameras, images, points)
    assert {"cameras.bin", "images.bin", "points3D.bin"} <= {p.name for p in folder.iterdir()}
    assert not [p for p in tmp_path.rglob(".*tmp-*")]

    cams2, imgs2, pts2 = read_colmap_model(folder)
    assert cams2.keys() == cameras.keys()
    for cid, intr in cameras.items():
        np.testing.assert_allclose(astuple(cams2[cid]), astuple(intr), rtol=0, atol=1e-9)
    assert [im.image_id for im in imgs2] == [1, 2, 5]
    for a, b in zip(images, imgs2):
        assert (a.camera_id, a.name) == (b.camera_id, b.name)
        np.testing.assert_allclose(b.pose.R, a.pose.R, atol=1e-9)
        np.testing.assert_allclose(b.pose.t, a.pose.t, atol=1e-9)
        np.testing.assert_allclose(b.keypoints, a.keypoints, atol=1e-9)
    order = np.argsort(points.ids)
    np.testing.assert_array_equal(pts2.ids, points.ids[order])
    np.testing.assert_allclose(pts2.xyz, points.xyz[order], atol=1e-9)
    np.testing.assert_array_equal(pts2.rgb, points.rgb[order])
    np.testing.assert_allclose(pts2.error, points.error[order], atol=1e-9)
    for j, k in enumerate(order):
        assert sorted(map(tuple, pts2.tracks[j].tolist())) == sorted(map(tuple, points.tracks[k].tolist()))

    # Observations come back on the images too, and a second write (with them) replaces the folder.
    im5 = imgs2[2]
    assert im5.point3D_ids[0] == NO_POINT and im5.point3D_ids[1] == points.ids[0]
    write_colmap_model(folder, cams2, imgs2, pts2)
    assert len(read_colmap_model(folder).images) == 3


def test_pycolmap_reads_our_folder(tmp_path):
    cameras, images, points = _model(1)
    folder = write_colmap_model(tmp_path / "model", cameras, images, points)
    rec = pycolmap.Reconstruction(str(folder))
    assert rec.num_images() == 3 and rec.num_points3D() == len(points)
    for cid, intr in cameras.items():
        cam = rec.cameras[cid]
        assert cam.model_name == "OPENCV" and (cam.width, cam.height) == (intr.width, intr.height)
        np.testing.assert_allclose(cam.params, [intr.fx, intr.fy, intr.cx + 0.5, intr.cy + 0.5, *intr.dist],
                                   rtol=0, atol=1e-12)
    for im in images:
        pim = rec.images[im.image_id]
        assert pim.name == im.name
        np.testing.assert_allclose(pim.projection_center(), im.pose.center, atol=1e-9)
        np.testing.assert_allclose(np.array([p.xy for p in pim.points2D]), im.keypoints + 0.5, atol=1e-12)
        # pycolmap's own projection of a 3D point vs ours: half a pixel apart, nothing else.
        X = im.pose.inverse().apply(np.array([[0.4, -0.3, 5.0]]))
        px, depth = PinholeCamera(cameras[im.camera_id], im.pose).project(X)
        np.testing.assert_allclose(depth, [5.0])
        np.testing.assert_allclose(pim.project_point(X[0]), px[0] + 0.5, atol=1e-6)
    np.testing.assert_allclose(rec.points3D[int(points.ids[2])].xyz, points.xyz[2])


def test_without_points_or_keypoints(tmp_path):
    cameras, images, _ = _model(2)
    bare = [ColmapImage(im.image_id, im.camera_id, im.name, im.pose) for im in images]
    cams, imgs, pts = read_colmap_model(write_colmap_model(tmp_path / "m", cameras, bare, None))
    assert pts is None
    assert all(im.keypoints is None and im.point3D_ids is None for im in imgs)


def test_bad_inputs(tmp_path):
    cameras, images, points = _model(3)
    bad = PointTracks(points.xyz[:1], points.rgb[:1], points.error[:1], [np.array([[1, 99]])])
    with pytest.raises(ValueError, match="no keypoint 99"):
        write_colmap_model(tmp_path / "a", cameras, images, bad)
    twice = PointTracks(points.xyz[:2], points.rgb[:2], points.error[:2], [np.array([[1, 0]]), np.array([[1, 0]])])
    with pytest.raises(ValueError, match="keypoint 0 of image 1"):
        write_colmap_model(tmp_path / "a", cameras, images, twice)
    wrong_ids = [ColmapImage(1, 3, "x", images[0].pose, images[0].keypoints, np.zeros(len(images[0].keypoints)))]
    with pytest.raises(ValueError, match="disagree"):
        write_colmap_model(tmp_path / "a", cameras, wrong_ids, None)
    assert not (tmp_path / "a").exists()
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="not a COLMAP model"):
        read_colmap_model(tmp_path / "empty")
