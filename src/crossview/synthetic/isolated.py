"""Stage-isolated inputs for the benches: each downstream stage gets upstream
outputs built from the truth, so its benchmark measures that stage alone.

- register: a ground cloud sampled from the truth along the drive (per-point camera
  visibility), then given an unknown similarity (any yaw, scale 0.2-5) and a smooth
  non-rigid drift along the path (accumulating yaw and scale drift) plus noise; and
  satellite outputs made from the truth DSM with noise and blurred edges.
- mesh: a fused cloud: satellite points on the DSM grid (with its noise) and true
  ground points on facades with visibility; cameras in UTM.
- texture: the truth mesh, the truth cameras and the rendered frames.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crossview.executor import Executor
from crossview.geometry.pinhole import Intrinsics, PinholeCamera
from crossview.geometry.transforms import SE3, Sim3, pose_under, rotation_from_axis_angle
from crossview.io.atomic import write_json
from crossview.io.pointcloud import SOURCE_GROUND, SOURCE_SATELLITE, PointCloud, Visibility
from crossview.workspace import Workspace


@dataclass(frozen=True)
class DriftSpec:
    """Drift accumulated over the whole path (the registration issue's bench: 3 deg, 3 %)."""

    yaw_total_deg: float = 3.0         # systematic heading drift at the end of the path
    yaw_walk_deg: float = 0.5          # random-walk part (std at the end of the path)
    scale_total: float = 0.03
    noise_m: float = 0.03


@dataclass(frozen=True)
class GroundSample:
    cloud: PointCloud                  # true positions, local frame of the truth; visibility: image ids
    keyframes: np.ndarray              # frame indices of the cameras (their image ids are these + 1)
    point_frame: np.ndarray            # (n,) the keyframe that sampled each point


def sample_ground_cloud(world, drive, K: Intrinsics, *, every: int = 10, px_step: int = 6,
                        max_range_m: float = 40.0, neighbours: int = 3) -> GroundSample:
    """What the ground cameras see: rays from every `every`-th frame on a pixel lattice,
    each hit kept with the ids of the nearby keyframes that also see it unoccluded."""
    from crossview.synthetic.ground_video import pixel_rays

    rays_all = pixel_rays(K)
    grid = np.zeros((K.height, K.width), bool)
    grid[px_step // 2::px_step, px_step // 2::px_step] = True
    rays = rays_all[grid.ravel()]
    kf = np.arange(0, len(drive.poses), every)
    xyz, nrm, tri, src = [], [], [], []
    for k, fi in enumerate(kf):
        pose = drive.poses[fi]
        d = rays @ pose.R
        h = world.caster.cast(np.broadcast_to(pose.center, d.shape).copy(), d)
        ok = h.hit & (h.t < max_range_m)
        xyz.append(h.points[ok]); nrm.append(h.normals[ok]); tri.append(h.tri[ok]); src.append(np.full(ok.sum(), k))
    xyz, nrm, tri, src = (np.concatenate(a) for a in (xyz, nrm, tri, src))
    # visibility lists hold COLMAP image ids, which are frame index + 1 (see _cameras_model)
    vis_lists: list[list[int]] = [[int(kf[k]) + 1] for k in src]
    for off in range(-neighbours, neighbours + 1):
        if off == 0:
            continue
        for k in range(len(kf)):
            j = k + off
            if not 0 <= j < len(kf):
                continue
            sel = np.flatnonzero(src == k)
            cam = PinholeCamera(K, drive.poses[kf[j]])
            px, depth = cam.project(xyz[sel])
            inside = (depth > 0.5) & K.in_image(px) & (depth < max_range_m)
            sel, px = sel[inside], px[inside]
            if not sel.size:
                continue
            c = cam.center
            v = xyz[sel] - c
            dist = np.linalg.norm(v, axis=1)
            h = world.caster.cast(np.broadcast_to(c, v.shape).copy(), v / dist[:, None])
            seen = h.hit & (np.abs(h.t - dist) < 0.02 * dist + 0.05)
            for i in sel[seen]:
                vis_lists[i].append(int(kf[j]) + 1)
    rgb = np.clip(world.albedo(xyz, nrm, tri)[:, :3] * 255 * 1.2, 0, 255).astype(np.uint8)
    cloud = PointCloud(xyz, rgb, nrm.astype(np.float32), np.full(len(xyz), SOURCE_GROUND, np.uint8),
                       Visibility.from_lists([sorted(set(v)) for v in vis_lists]))
    return GroundSample(cloud, kf, kf[src])


def drift_poses(drive, spec: DriftSpec, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame: drifted centres (n, 3), drift yaw (n,) rad and drift scale (n,)."""
    c = drive.centers
    step = np.r_[0, np.linalg.norm(np.diff(c, axis=0), axis=1)]
    s = np.cumsum(step)
    frac = s / max(s[-1], 1e-9)
    walk = np.cumsum(rng.normal(0, 1, len(s)) * np.sqrt(np.diff(np.r_[0, frac]))) * np.radians(spec.yaw_walk_deg)
    from scipy.ndimage import gaussian_filter1d

    yaw = np.radians(spec.yaw_total_deg) * frac + gaussian_filter1d(walk, 15)
    scale = 1.0 + spec.scale_total * frac
    d = np.diff(c, axis=0)
    cy, sy = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    rot = np.stack([cy * d[:, 0] - sy * d[:, 1], sy * d[:, 0] + cy * d[:, 1], d[:, 2]], axis=1) * scale[:-1, None]
    drifted = np.vstack([c[:1], c[:1] + np.cumsum(rot, axis=0)])
    return drifted, yaw, scale


def distort(sample: GroundSample, drive, spec: DriftSpec, rng: np.random.Generator
            ) -> tuple[PointCloud, list[SE3], Sim3]:
    """Apply drift then an unknown similarity: the cloud and cam_from_world poses a
    monocular reconstruction would give; returns the similarity too (truth)."""
    drifted, yaw, scale = drift_poses(drive, spec, rng)
    yaw_rot = lambda a: rotation_from_axis_angle([0, 0, a])  # noqa: E731
    f = sample.point_frame
    local = sample.cloud.xyz - drive.centers[f]
    cy, sy = np.cos(yaw[f]), np.sin(yaw[f])
    moved = np.stack([cy * local[:, 0] - sy * local[:, 1], sy * local[:, 0] + cy * local[:, 1], local[:, 2]], axis=1)
    xyz = drifted[f] + moved * scale[f, None] + rng.normal(0, spec.noise_m, local.shape)
    poses = []
    for i, p in enumerate(drive.poses):
        Rw = yaw_rot(yaw[i]) @ p.R.T                    # world_from_cam rotation after drift
        poses.append(SE3(Rw, drifted[i]).inverse())
    S = Sim3(rotation_from_axis_angle([0, 0, rng.uniform(0, 2 * np.pi)]),
             rng.uniform(-500, 500, 3) * np.array([1, 1, 0.1]), float(np.exp(rng.uniform(np.log(0.2), np.log(5)))))
    normals = sample.cloud.normals
    cloud = PointCloud(S.apply(xyz), sample.cloud.rgb,
                       None if normals is None else S.rotate(normals).astype(np.float32),
                       sample.cloud.source, sample.cloud.visibility)
    return cloud, [pose_under(p, S) for p in poses], S




# -- satellite-side outputs from the truth ------------------------------------------------

def satellite_from_truth(ws: Workspace, world, rng: np.random.Generator, *, gsd: float = 0.5,
                         noise_m: float = 0.4, edge_blur_cells: float = 1.2) -> None:
    """satellite/{dsm,ortho,ndvi}.tif and cloud.las as a good satellite MVS would give:
    the truth DSM blurred at edges (matching windows), with noise; a true orthophoto."""
    from scipy.ndimage import gaussian_filter

    from crossview.io.pointcloud import write_las
    from crossview.io.raster import Raster, read_raster, write_raster
    from crossview.synthetic.render import Lighting, shade, sun_direction

    truth = read_raster(ws.truth("dsm.tif"), bands=1)
    z = truth.data.astype(np.float64)
    valid = np.isfinite(z)
    zf = gaussian_filter(np.where(valid, z, np.nanmedian(z)), edge_blur_cells)
    dsm = (zf + rng.normal(0, noise_m, z.shape)).astype(np.float32)
    dsm[~valid] = np.nan
    crs = truth.crs
    write_raster(ws.satellite("dsm.tif"), Raster(dsm, truth.transform, crs, float("nan"), ("height",)))
    # true orthophoto: vertical rays through each cell centre, shaded by a mid-morning sun
    rows, cols = np.mgrid[0:z.shape[0], 0:z.shape[1]]
    X, Y = truth.transform @ (cols.ravel() + 0.5, rows.ravel() + 0.5)
    o = world.frame.origin
    caster = world.caster
    origins = np.stack([X - o[0], Y - o[1], np.full(X.shape, caster.zmax + 10.0)], axis=1)
    dirs = np.tile([0.0, 0.0, -1.0], (len(origins), 1))
    hits = caster.cast(origins, dirs)
    rad = shade(caster, hits, world.albedo, Lighting(sun_direction(55.0, 150.0), 1.0, 0.25), 4)
    ortho = np.clip(rad * 900, 0, 2047).astype(np.uint16).T.reshape(4, *z.shape)
    write_raster(ws.satellite("ortho.tif"), Raster(ortho, truth.transform, crs, 0, ("R", "G", "B", "NIR")))
    r, nir = ortho[0].astype(np.float32), ortho[3].astype(np.float32)
    ndvi = np.where(r + nir > 0, (nir - r) / np.maximum(r + nir, 1e-6), np.nan).astype(np.float32)
    write_raster(ws.satellite("ndvi.tif"), Raster(ndvi, truth.transform, crs, float("nan"), ("ndvi",)))
    ok = np.isfinite(dsm.ravel())
    xyz = np.stack([X, Y, dsm.ravel().astype(np.float64)], axis=1)[ok]
    rgb = np.clip(ortho[:3].reshape(3, -1).T[ok] / 8, 0, 255).astype(np.uint8)
    write_las(ws.satellite("cloud.las"), PointCloud(xyz, rgb, None, np.full(len(xyz), SOURCE_SATELLITE, np.uint8)),
              crs_wkt=world.frame.crs_wkt)
    write_json(ws.satellite("pairs.json"), {"isolated": "built from the truth DSM for a stage bench"})


def _cameras_model(folder, K: Intrinsics, drive, frame_ids, poses_world: list[SE3]):
    """COLMAP model of the given frames: image id = frame index + 1 (COLMAP counts from
    1), name frame_NNNNNN.png with the 0-based video frame index."""
    from crossview.io.colmap import ColmapImage, write_colmap_model

    images = [ColmapImage(int(i) + 1, 1, f"frame_{int(i):06d}.png", poses_world[int(i)]) for i in frame_ids]
    write_colmap_model(folder, {1: K}, images)


def _utm_pose(p: SE3, frame) -> SE3:
    C = frame.local_to_utm(p.center[None])[0]
    return SE3(p.R, -p.R @ C)


def ground_for_registration(ws: Workspace, world, drive, K: Intrinsics, rng: np.random.Generator,
                            spec: DriftSpec = DriftSpec()) -> Sim3:
    """ground/{dense.las, trajectory.tum, intrinsics.json, sparse/} of a drifted,
    unscaled reconstruction; the truth of each dense point goes to truth/isolated_ground.npz."""
    from crossview.io.pointcloud import write_las
    from crossview.io.trajectory import write_tum

    sample = sample_ground_cloud(world, drive, K)
    cloud, poses, S = distort(sample, drive, spec, rng)
    write_las(ws.ground("dense.las"), cloud)
    write_tum(ws.ground("trajectory.tum"), drive.timestamps, [p.inverse() for p in poses])
    write_json(ws.ground("intrinsics.json"), K.to_dict())
    _cameras_model(ws.ground("sparse"), K, drive, sample.keyframes, poses)
    np.savez_compressed(ws.truth("isolated_ground.npz"), true_xyz=sample.cloud.xyz, similarity=S.matrix())
    return S


def fused_for_meshing(ws: Workspace, world, drive, K: Intrinsics, rng: np.random.Generator,
                      sat_noise_m: float = 0.4, ground_noise_m: float = 0.02) -> None:
    """registration/fused.las (UTM) with visibility and registration/cameras/ (UTM)."""
    from crossview.io.pointcloud import write_las
    from crossview.io.raster import read_raster

    truth = read_raster(ws.truth("dsm.tif"), bands=1)
    z = truth.data.astype(np.float64)
    rows, cols = np.mgrid[0:z.shape[0], 0:z.shape[1]]
    X, Y = truth.transform @ (cols.ravel() + 0.5, rows.ravel() + 0.5)
    ok = np.isfinite(z.ravel())
    sat_xyz = np.stack([X, Y, z.ravel() + rng.normal(0, sat_noise_m, z.size)], axis=1)[ok]
    # satellite points carry no cameras (they get vertical rays) and an upward normal
    up = np.tile(np.array([0, 0, 1], np.float32), (len(sat_xyz), 1))
    sat = PointCloud(sat_xyz, np.full((len(sat_xyz), 3), 128, np.uint8), up,
                     np.full(len(sat_xyz), SOURCE_SATELLITE, np.uint8), Visibility.from_lists([[]] * len(sat_xyz)))
    sample = sample_ground_cloud(world, drive, K)
    g = sample.cloud
    g_xyz = world.frame.local_to_utm(g.xyz + rng.normal(0, ground_noise_m, g.xyz.shape))
    ground = PointCloud(g_xyz, g.rgb, g.normals, g.source, g.visibility)
    write_las(ws.registration("fused.las"), sat.concat([ground]), crs_wkt=world.frame.crs_wkt)
    utm = [_utm_pose(p, world.frame) for p in drive.poses]
    _cameras_model(ws.registration("cameras"), K, drive, sample.keyframes, utm)


TEXTURE_HOLDOUT_EVERY = 10   # the texture bench holds out frames with index % 10 == 0


def mesh_for_texturing(ws: Workspace, world, drive, K: Intrinsics) -> None:
    """The truth mesh and the truth cameras of every frame but the held-out ones
    (index % TEXTURE_HOLDOUT_EVERY == 0), which the texture bench renders into."""
    from crossview.io.mesh import Mesh, write_mesh

    write_mesh(ws.mesh("mesh.ply"), Mesh(world.city.vertices, world.city.faces))
    world.frame.save(ws.mesh("offset.json"))
    utm = [_utm_pose(p, world.frame) for p in drive.poses]
    kept = np.flatnonzero(np.arange(len(drive.poses)) % TEXTURE_HOLDOUT_EVERY != 0)
    _cameras_model(ws.registration("cameras"), K, drive, kept, utm)


# Stages whose isolated inputs and evaluation read only the satellite images, the truth
# DSM, mesh and frame: their bench world needs no video (nor the drive truth and GPS
# written with it); `fused_for_meshing` casts the drive's rays into the world itself.
VIDEO_FREE_STAGES = ("satellite", "mesh")


def needs_video(stage: str) -> bool:
    return stage not in VIDEO_FREE_STAGES


def prepare_for(stage: str, ws: Workspace, scene: str, seed: int, executor: Executor) -> None:
    """Write the upstream outputs `stage` reads, from the truth."""
    from crossview.synthetic.generate import SIZES, _seed, get_drive
    from crossview.synthetic.world import get_world

    if stage == "ground":
        # issue #5's numbers are without GPS (the fixes would take the drift out)
        ws.gps_path.unlink(missing_ok=True)
        return
    if stage in ("satellite", "evaluate"):
        return
    world = get_world(scene, seed)
    drive = get_drive(scene, seed)
    K = SIZES[scene].video.intrinsics()
    if stage == "register":
        satellite_from_truth(ws, world, _seed(seed, "iso-sat"))
        ground_for_registration(ws, world, drive, K, _seed(seed, "iso-drift"))
    elif stage == "mesh":
        satellite_from_truth(ws, world, _seed(seed, "iso-sat"))
        fused_for_meshing(ws, world, drive, K, _seed(seed, "iso-fused"))
    elif stage == "texture":
        satellite_from_truth(ws, world, _seed(seed, "iso-sat"))
        mesh_for_texturing(ws, world, drive, K)
    else:
        raise ValueError(f"no isolated inputs for stage {stage}")
