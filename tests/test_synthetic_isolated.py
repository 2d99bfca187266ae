"""Stage-isolated bench inputs built from the truth of the small city."""
import numpy as np
import pytest

from crossview.synthetic.isolated import DriftSpec, distort, drift_poses, sample_ground_cloud

SCENE, SEED = "small", 0


@pytest.fixture(scope="module")
def world_drive():
    from crossview.synthetic.generate import SIZES, get_drive
    from crossview.synthetic.world import get_world

    return get_world(SCENE, SEED), get_drive(SCENE, SEED), SIZES[SCENE].video.intrinsics()


@pytest.fixture(scope="module")
def sample(world_drive):
    w, d, K = world_drive
    return sample_ground_cloud(w, d, K, every=15, px_step=8)


def test_ground_sample_visibility_is_real(world_drive, sample):
    from crossview.geometry.pinhole import PinholeCamera

    w, d, K = world_drive
    c = sample.cloud
    assert len(c) > 5000 and c.visibility is not None
    counts = c.visibility.counts
    assert counts.min() >= 1 and np.mean(counts > 1) > 0.5        # most points seen by several cameras
    rng = np.random.default_rng(0)
    for i in rng.choice(len(c), 200, replace=False):
        for image_id in c.visibility.views_of(i):
            px, depth = PinholeCamera(K, d.poses[image_id - 1]).project(c.xyz[i][None])
            assert depth[0] > 0 and K.in_image(px)[0]
    # points lie on the truth surface
    down = w.caster.cast(c.xyz[:500] + c.normals[:500] * 0.05, -c.normals[:500].astype(float))
    assert np.nanmedian(down.t) < 0.06


def test_drift_is_smooth_and_of_the_requested_size(world_drive):
    _, d, _ = world_drive
    drifted, yaw, scale = drift_poses(d, DriftSpec(yaw_total_deg=3.0, yaw_walk_deg=0.0, scale_total=0.03),
                                      np.random.default_rng(1))
    assert np.degrees(yaw[-1]) == pytest.approx(3.0, abs=0.05) and scale[-1] == pytest.approx(1.03)
    assert np.allclose(drifted[0], d.centers[0])
    end_err = np.linalg.norm(drifted[-1] - d.centers[-1])
    assert 0.5 < end_err < 0.1 * d.length_m


def test_distortion_hides_a_similarity_that_undoes_it(world_drive, sample):
    _, d, _ = world_drive
    spec = DriftSpec(yaw_total_deg=0.0, yaw_walk_deg=0.0, scale_total=0.0, noise_m=0.0)
    cloud, poses, S = distort(sample, d, spec, np.random.default_rng(2))
    assert 0.2 <= S.s <= 5
    back = S.inverse().apply(cloud.xyz)
    assert np.max(np.abs(back - sample.cloud.xyz)) < 1e-6
    C = np.array([p.center for p in poses])
    assert np.allclose(S.inverse().apply(C), d.centers, atol=1e-6)
    # the poses still see their own points: reprojection is invariant under a similarity
    from crossview.geometry.pinhole import PinholeCamera

    K = world_drive[2]
    i = 0
    fid = sample.cloud.visibility.views_of(i)[0] - 1
    px_true, _ = PinholeCamera(K, d.poses[fid]).project(sample.cloud.xyz[i][None])
    px_dist, _ = PinholeCamera(K, poses[fid]).project(cloud.xyz[i][None])
    assert np.allclose(px_true, px_dist, atol=1e-6)
