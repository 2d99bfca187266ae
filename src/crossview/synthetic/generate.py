"""`crossview synth WS --scene S --seed N`: write a complete workspace (inputs +
truth) of the synthetic city. Deterministic: the same scene and seed give the same
files. Satellite images, the truth DSM and the video frames are rendered in blocks
as executor tasks; every worker rebuilds the world from (scene, seed)."""
from __future__ import annotations

import functools
import json
import logging
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from crossview import __version__
from crossview.errors import InputError
from crossview.executor import Executor
from crossview.synthetic.ground_video import Exposure, VideoSpec, pixel_rays, render_frame, to_bgr8, vignetting
from crossview.synthetic.render import Lighting, sun_direction
from crossview.synthetic.satellite_views import SatelliteView, plan_views, render_view_rows
from crossview.synthetic.world import SITE_LAT, SITE_LON, get_layout, scene_bounds, site_frame, world_for
from crossview.workspace import Workspace

log = logging.getLogger("crossview.synth")

TRUTH_VERSION = 3               # 2: truth mesh of outside-visible faces; 3: drive without heading spins at corners
SAT_BLOCK_ROWS = 256            # a multiple of MS_FACTOR
FRAMES_PER_TASK = 40
DSM_GSD = 0.5


@dataclass(frozen=True)
class SceneSize:
    views: int
    drive_m: float
    speed_mps: float
    video: VideoSpec


# Video sizes are what the 10-minute budget for `medium` on 2 cores allows (~0.2 s
# of ray casting per 480x300 frame); the rates are the real 30 fps.
SIZES = {
    "small": SceneSize(4, 200.0, 10.0, VideoSpec(480, 300)),
    "medium": SceneSize(8, 1000.0, 11.0, VideoSpec(512, 320)),
    "large": SceneSize(12, 2500.0, 12.0, VideoSpec(512, 320)),
}


def _seed(seed: int, purpose: str, *idx: int) -> np.random.Generator:
    from crossview.synthetic.scene import CitySpec

    return np.random.default_rng(CitySpec.seed_for(seed, purpose, *idx))


@lru_cache(maxsize=2)
def get_views(scene: str, seed: int) -> tuple[SatelliteView, ...]:
    return tuple(plan_views(SIZES[scene].views, _seed(seed, "views"), scene_bounds(scene, seed),
                            (SITE_LON, SITE_LAT), convergence_deg=site_frame().grid_convergence_deg()))


# -- executor tasks (module level so Dask can pickle them by reference) ---------------

def _sat_block(task: tuple[str, int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    scene, seed, vi, r0, r1 = task
    view = get_views(scene, seed)[vi]
    w = world_for(scene, seed, _rows_footprint(view, r0, r1, scene_bounds(scene, seed)))
    albedo = functools.partial(w.albedo, min_feature_m=view.gsd_m)
    return render_view_rows(view, w.caster, albedo, _seed(seed, "sat-noise", vi, r0), r0, r1)


def _rows_footprint(view: SatelliteView, r0: int, r1: int, bounds) -> tuple[float, float, float, float]:
    """Ground box that rows [r0, r1) of a view can see, shadow casters included."""
    zmin, zmax = bounds[4], bounds[5]
    W = view.width
    px = np.array([[c, r] for c in (0, W - 1) for r in (r0, r1 - 1)], float)
    d = view.camera.ray_directions(px)
    C = view.camera.center
    pts = [C + d * ((C[2] - z) / -d[:, 2])[:, None] for z in (zmin, zmax)]
    xy = np.vstack(pts)[:, :2]
    sun = view.sun_grid
    reach = (zmax - zmin) / max(sun[2], 0.1)          # a building this far towards the sun shades the rows
    xy = np.vstack([xy, xy + sun[:2] / max(np.linalg.norm(sun[:2]), 1e-9) * reach])
    return (xy[:, 0].min() - 5, xy[:, 1].min() - 5, xy[:, 0].max() + 5, xy[:, 1].max() + 5)


def _dsm_block(task: tuple[str, int, np.ndarray, np.ndarray]) -> np.ndarray:
    scene, seed, xs, ys = task
    w = world_for(scene, seed, (xs.min() - 1, ys.min() - 1, xs.max() + 1, ys.max() + 1))
    X, Y = np.meshgrid(xs, ys)
    return w.caster.heights_from_above(X, Y)


def _frame_block(task) -> list[np.ndarray]:
    scene, seed, indices, poses, gains = task
    w = world_for(scene, seed, _poses_box(poses))
    spec = SIZES[scene].video
    K = spec.intrinsics()
    rays = _rays(scene)
    vig = vignetting(K)
    light = _video_light(scene, seed)
    out = []
    for i, pose, g in zip(indices, poses, gains):
        rad = render_frame(w.caster, w.albedo, light, rays, pose, K)
        out.append(to_bgr8(rad, g, _seed(seed, "frame-noise", int(i)), vig))
    return out


VIDEO_RANGE_M = 300.0     # what a frame shows of a tiled city; beyond it, haze hides the cut


def _poses_box(poses) -> tuple[float, float, float, float]:
    c = np.array([p.center for p in poses])
    return (c[:, 0].min() - VIDEO_RANGE_M, c[:, 1].min() - VIDEO_RANGE_M,
            c[:, 0].max() + VIDEO_RANGE_M, c[:, 1].max() + VIDEO_RANGE_M)


@lru_cache(maxsize=2)
def _rays(scene: str) -> np.ndarray:
    return pixel_rays(SIZES[scene].video.intrinsics())


def _video_light(scene: str, seed: int) -> Lighting:
    rng = _seed(seed, "video-sun")
    return Lighting(sun_direction(float(rng.uniform(35, 60)), float(rng.uniform(120, 240))), 1.0, 0.3)


# -- the generator -------------------------------------------------------------------

@dataclass(frozen=True)
class TruthWorld:
    """What the writers of inputs and truth need in the main process: the frame, the
    bounds, the layout; the full mesh only when the truth mesh is written."""

    scene: str
    seed: int

    @property
    def frame(self):
        return site_frame()

    @property
    def bounds(self):
        return scene_bounds(self.scene, self.seed)

    @property
    def city(self):
        return get_layout(self.scene, self.seed)

    def mesh(self):
        from crossview.synthetic.city import city_mesh

        v, f, _, _ = city_mesh(self.city)
        return v, f


def main(args) -> int:
    from crossview.config import ExecutorConfig

    with Executor(getattr(args, "scheduler", None), ExecutorConfig()) as ex:
        out = generate(Path(args.workspace), args.scene, args.seed, ex)
    print(json.dumps(out))
    return 0


def world_marker(scene: str, seed: int) -> dict:
    # TRUTH_VERSION is bumped when the written world changes, so cached worlds regenerate
    return {"scene": scene, "seed": seed, "crossview_version": __version__, "truth_version": TRUTH_VERSION}


def is_current(root: Path, scene: str, seed: int, *, video: bool = True) -> bool:
    """True when `root` holds this very world, as this version writes it; with
    `video=False` the satellite part is enough (a world generated without the video)."""
    marker = Workspace(root).truth("synth.json")
    if not marker.exists():
        return False
    want = world_marker(scene, seed)
    got = json.loads(marker.read_text())
    return {k: got.get(k) for k in want} == want and (not video or bool(got.get("video")))


def generate(root: Path, scene: str, seed: int, executor: Executor, *, video: bool = True) -> dict:
    """The world in `root`: satellite images, truth DSM and scene, config; then, with
    `video`, the ground video, drive truth and GPS, by far the most expensive part.

    The marker (truth/synth.json) is written after each part; `"video": null` records a
    world without the video, which a later call with `video=True` completes (the same
    files as one whole generation)."""
    ws = Workspace(root)
    marker = ws.truth("synth.json")
    want = world_marker(scene, seed)
    if is_current(root, scene, seed, video=video):
        log.info("synthetic %s/%d already in %s", scene, seed, ws.root)
        return json.loads(marker.read_text())
    from crossview.io.atomic import write_json
    from crossview.synthetic import truth as truth_io

    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    w = TruthWorld(scene, seed)
    if is_current(root, scene, seed, video=False):
        summary = json.loads(marker.read_text())          # the satellite part is there: add the video
        log.info("synthetic %s/%d in %s has no video yet: adding it", scene, seed, ws.root)
    else:
        if ws.satellite_images() or ws.ground_videos() or ws.ground_frames():
            raise InputError("folder already holds inputs of another world; use an empty folder", ws.root)
        timings["city_s"] = time.perf_counter() - t0
        t = time.perf_counter()
        views = get_views(scene, seed)
        sat = truth_io.write_satellite_inputs(ws, w, views, _render_full_views(executor, scene, seed, views))
        timings["satellite_s"] = time.perf_counter() - t
        t = time.perf_counter()
        dsm_info = truth_io.write_truth_dsm(ws, w, _truth_dsm(executor, scene, seed, w), DSM_GSD)
        truth_io.write_truth_scene(ws, w, views)
        timings["truth_s"] = time.perf_counter() - t
        truth_io.write_config(ws, scene)
        # the marker holds no timings: the same scene and seed must give identical files
        summary = {**want, "views": sat, "dsm": dsm_info, "video": None}
        write_json(marker, summary)
    if video:
        t = time.perf_counter()
        summary = {**summary, "video": _write_video(ws, executor, scene, seed, w)}
        timings["video_s"] = time.perf_counter() - t
        write_json(marker, summary)
    timings["wall_s"] = time.perf_counter() - t0
    log.info("synthetic %s/%d written to %s in %.1f s (%s)", scene, seed, ws.root, timings["wall_s"],
             ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))
    return {**summary, "timings_s": {k: round(v, 2) for k, v in timings.items()}}


def _render_full_views(executor: Executor, scene: str, seed: int, views):
    """Yields (view index, pan, ms), each view assembled from its row blocks; the blocks
    of all views stream through the executor so workers never wait for the writer."""
    blocks = [(scene, seed, vi, r0, min(v.height, r0 + SAT_BLOCK_ROWS))
              for vi, v in enumerate(views) for r0 in range(0, v.height, SAT_BLOCK_ROWS)]
    parts: list = []
    for task, part in zip(blocks, executor.imap(_sat_block, blocks, desc="satellite", unit="block")):
        parts.append(part)
        vi, r1 = task[2], task[4]
        if r1 == views[vi].height:
            yield vi, np.concatenate([p for p, _ in parts], axis=0), np.concatenate([m for _, m in parts], axis=1)
            parts = []


def _truth_dsm(executor: Executor, scene: str, seed: int, w) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xmin, ymin, xmax, ymax = w.bounds[:4]
    xs = np.arange(np.floor(xmin / DSM_GSD) * DSM_GSD + DSM_GSD / 2, xmax, DSM_GSD)
    ys = np.arange(np.ceil(ymax / DSM_GSD) * DSM_GSD - DSM_GSD / 2, ymin, -DSM_GSD)
    step = 256
    blocks = [(scene, seed, xs, ys[r:r + step]) for r in range(0, len(ys), step)]
    rows = executor.map(_dsm_block, blocks, desc="truth DSM", unit="block")
    return xs, ys, np.concatenate(rows, axis=0)


@lru_cache(maxsize=2)
def get_drive(scene: str, seed: int):
    from crossview.synthetic.city import street_graph_path
    from crossview.synthetic.drive import drive_along

    city = get_layout(scene, seed)
    rng = _seed(seed, "drive")
    centerline = street_graph_path(city, SIZES[scene].drive_m, rng)
    from crossview.synthetic.materials import ROAD, ROAD_MARKING

    def is_road(x, y):
        return np.isin(city.ground_class(x, y), (ROAD, ROAD_MARKING))

    size = SIZES[scene]
    return drive_along(centerline, city.terrain_height, rng, fps=size.video.fps, speed_mps=size.speed_mps,
                       is_road=is_road)


def _write_video(ws: Workspace, executor: Executor, scene: str, seed: int, w) -> dict:
    from crossview.io.video import write_video
    from crossview.synthetic import truth as truth_io

    size = SIZES[scene]
    drive = get_drive(scene, seed)
    n = len(drive.poses)
    starts = range(0, n, FRAMES_PER_TASK)
    lum = np.concatenate(list(executor.imap(
        _preview_luminance, [(scene, seed, drive.poses[s:s + FRAMES_PER_TASK]) for s in starts],
        desc="exposure", unit="chunk")))
    expo = Exposure(_seed(seed, "exposure"))
    gains = np.array([expo(v) for v in lum])
    chunks = [(scene, seed, list(range(s, min(n, s + FRAMES_PER_TASK))), drive.poses[s:s + FRAMES_PER_TASK],
               gains[s:s + FRAMES_PER_TASK]) for s in starts]

    def frames():
        for block in executor.imap(_frame_block, chunks, desc="video", unit="chunk"):
            yield from block

    write_video(ws.ground_inputs / "video.mp4", frames(), fps=size.video.fps)
    truth_io.write_drive_truth(ws, w, drive, size.video.intrinsics(), _seed(seed, "gps"))
    return {"frames": n, "length_m": round(drive.length_m, 1), "size": [size.video.width, size.video.height],
            "fps": size.video.fps}


def _preview_luminance(task) -> np.ndarray:
    """Median radiance of each frame on a 1/8-size preview: what auto-exposure meters."""
    scene, seed, poses = task
    w = world_for(scene, seed, _poses_box(poses))
    K = SIZES[scene].video.intrinsics().scaled(1 / 8)
    rays = pixel_rays(K)
    light = _video_light(scene, seed)
    return np.array([float(np.median(render_frame(w.caster, w.albedo, light, rays, p, K))) for p in poses])
