"""Intrinsics / PinholeCamera against OpenCV and pycolmap as independent references."""
import cv2
import numpy as np
import pycolmap
import pytest

from crossview.geometry.pinhole import Intrinsics, PinholeCamera, from_colmap_pixels, to_colmap_pixels
from crossview.geometry.transforms import SE3, rotation_from_axis_angle

# A wide-angle action-camera-like lens: strong barrel distortion, small decentring.
WIDE = Intrinsics(1280, 960, 610.0, 612.5, 641.3, 478.9, k1=-0.28, k2=0.075, p1=8e-4, p2=-5e-4)


def _normalized_in_fov(rng, n, intr=WIDE):
    # Normalized coordinates out to the image corners (where distortion is largest).
    xmax = (intr.width / 2) / intr.fx * 1.15
    ymax = (intr.height / 2) / intr.fy * 1.15
    return np.column_stack([rng.uniform(-xmax, xmax, n), rng.uniform(-ymax, ymax, n)])


def _random_pose(rng) -> SE3:
    return SE3.from_Rt(rotation_from_axis_angle(rng.normal(size=3) * 0.5), rng.normal(size=3))


def test_project_matches_cv2_project_points():
    rng = np.random.default_rng(0)
    xn = _normalized_in_fov(rng, 500)
    z = rng.uniform(1.0, 50.0, len(xn))
    Xc = np.column_stack([xn * z[:, None], z])
    ref, _ = cv2.projectPoints(Xc, np.zeros(3), np.zeros(3), WIDE.K, WIDE.dist)
    np.testing.assert_allclose(WIDE.project_cam(Xc), ref.reshape(-1, 2), atol=1e-6)

    pose = _random_pose(rng)
    cam = PinholeCamera(WIDE, pose)
    Xw = pose.inverse().apply(Xc)
    rvec, _ = cv2.Rodrigues(pose.R)
    ref, _ = cv2.projectPoints(Xw, rvec, pose.t, WIDE.K, WIDE.dist)
    px, depth = cam.project(Xw)
    np.testing.assert_allclose(px, ref.reshape(-1, 2), atol=1e-6)
    np.testing.assert_allclose(depth, z, atol=1e-9)


def test_undistort_matches_cv2_and_inverts_distort():
    rng = np.random.default_rng(1)
    xn = _normalized_in_fov(rng, 500)
    xd = WIDE.distort(xn)
    np.testing.assert_allclose(WIDE.undistort_normalized(xd), xn, atol=1e-10)

    px = WIDE.project_cam(np.column_stack([xn, np.ones(len(xn))]))
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 500, 1e-10)
    ref = cv2.undistortPoints(px.reshape(-1, 1, 2), WIDE.K, WIDE.dist, P=WIDE.K, criteria=criteria)
    ours = WIDE.undistort_points(px)
    np.testing.assert_allclose(ours, ref.reshape(-1, 2), atol=1e-6)
    np.testing.assert_allclose(ours, xn * [WIDE.fx, WIDE.fy] + [WIDE.cx, WIDE.cy], atol=1e-7)


def test_unproject_and_rays():
    rng = np.random.default_rng(2)
    pose = _random_pose(rng)
    cam = PinholeCamera(WIDE, pose)
    px = rng.uniform([0, 0], [WIDE.width - 1, WIDE.height - 1], (200, 2))
    depth = rng.uniform(2, 30, len(px))
    Xc = WIDE.unproject(px, depth)
    np.testing.assert_allclose(Xc[:, 2], depth)
    np.testing.assert_allclose(WIDE.project_cam(Xc), px, atol=1e-8)
    np.testing.assert_allclose(WIDE.unproject(px)[:, 2], 1.0)

    d = cam.ray_directions(px)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    Xw = cam.center + d * rng.uniform(1, 20, (len(px), 1))
    back, z = cam.project(Xw)
    np.testing.assert_allclose(back, px, atol=1e-8)
    assert np.all(z > 0)


def test_pycolmap_camera_agrees_after_half_pixel_shift():
    rng = np.random.default_rng(3)
    cam = WIDE.to_pycolmap(camera_id=4)
    assert cam.model_name == "OPENCV" and cam.camera_id == 4
    np.testing.assert_allclose(cam.params, [WIDE.fx, WIDE.fy, WIDE.cx + 0.5, WIDE.cy + 0.5, *WIDE.dist])

    xn = _normalized_in_fov(rng, 300)
    Xc = np.column_stack([xn, np.ones(len(xn))]) * rng.uniform(1, 10, (len(xn), 1))
    ours = WIDE.project_cam(Xc)
    np.testing.assert_allclose(cam.img_from_cam(Xc), to_colmap_pixels(ours), atol=1e-6)
    np.testing.assert_allclose(from_colmap_pixels(cam.img_from_cam(Xc)), ours, atol=1e-6)
    np.testing.assert_allclose(cam.cam_from_img(to_colmap_pixels(ours)), WIDE.unproject(ours)[:, :2], atol=1e-8)

    assert Intrinsics.from_pycolmap(cam) == WIDE


@pytest.mark.parametrize("model,params", [
    ("SIMPLE_PINHOLE", [500.0, 320.5, 240.5]),
    ("PINHOLE", [500.0, 505.0, 320.5, 240.5]),
    ("SIMPLE_RADIAL", [500.0, 320.5, 240.5, -0.05]),
    ("RADIAL", [500.0, 320.5, 240.5, -0.05, 0.01]),
])
def test_from_pycolmap_models_project_like_pycolmap(model, params):
    cam = pycolmap.Camera(model=model, width=640, height=480, params=params)
    intr = Intrinsics.from_pycolmap(cam)
    rng = np.random.default_rng(4)
    Xc = np.column_stack([rng.uniform(-0.6, 0.6, (50, 2)), np.ones(50)])
    np.testing.assert_allclose(intr.project_cam(Xc) + 0.5, cam.img_from_cam(Xc), atol=1e-9)


def test_from_pycolmap_rejects_other_models():
    cam = pycolmap.Camera(model="OPENCV_FISHEYE", width=640, height=480, params=[500, 500, 320, 240, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="OPENCV_FISHEYE"):
        Intrinsics.from_pycolmap(cam)


def _blob_centroid(img: np.ndarray) -> np.ndarray:
    ys, xs = np.indices(img.shape)
    return np.array([(xs * img).sum(), (ys * img).sum()]) / img.sum()


@pytest.mark.parametrize("factor,interp", [(0.5, cv2.INTER_AREA), (2.0, cv2.INTER_LINEAR), (0.75, cv2.INTER_AREA)])
def test_scaled_matches_cv2_resize(factor, interp):
    # Render a smooth blob where a 3D point projects, resize the image with OpenCV,
    # and find the blob again: it must sit where the scaled intrinsics project the point.
    intr = Intrinsics(320, 240, 300.0, 300.0, 160.3, 119.7, k1=-0.1, k2=0.01)
    X = np.array([[0.21, -0.13, 2.0]])
    u, v = intr.project_cam(X)[0]
    ys, xs = np.indices((intr.height, intr.width))
    img = np.exp(-((xs - u) ** 2 + (ys - v) ** 2) / (2 * 6.0 ** 2)).astype(np.float64)
    small = intr.scaled(factor)
    resized = cv2.resize(img, (small.width, small.height), interpolation=interp)
    found = _blob_centroid(resized)
    # Linear resampling keeps a smooth blob's centroid; a half-pixel slip in the
    # principal point would show as 0.25 px or more.
    np.testing.assert_allclose(small.project_cam(X)[0], found, atol=1e-3)
    assert (small.width, small.height) == (round(320 * factor), round(240 * factor))

    # pycolmap's rescale works in its own convention; the shift must commute.
    pc = intr.to_pycolmap()
    pc.rescale(small.width, small.height)
    back = Intrinsics.from_pycolmap(pc)
    assert (back.width, back.height) == (small.width, small.height)
    np.testing.assert_allclose([back.fx, back.fy, back.cx, back.cy], [small.fx, small.fy, small.cx, small.cy],
                               rtol=1e-12)


def test_dict_round_trip_and_convention_check():
    d = WIDE.to_dict()
    assert d["convention"] == "opencv-pixel-centre"
    assert Intrinsics.from_dict(d) == WIDE
    with pytest.raises(ValueError, match="convention"):
        Intrinsics.from_dict({**d, "convention": "colmap"})


def test_in_image_edges():
    cam = PinholeCamera(Intrinsics(10, 8, 10, 10, 4.5, 3.5), SE3.identity())
    px = np.array([[-0.5, 0], [-0.51, 0], [9.49, 7.49], [9.5, 0], [0, 7.5], [np.nan, 1]])
    assert cam.in_image(px).tolist() == [True, False, True, False, False, False]
    assert cam.in_image(np.array([[0.0, 0.0], [1.0, 1.0]]), margin=1).tolist() == [False, True]
