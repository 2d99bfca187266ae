"""Typed configuration with a default for every parameter the method names.

`WS/config.yaml` holds only what the user changes; every missing key takes the
default below (the seed chapter's value where it gives one, cited by section).
Unknown keys, wrong types and out-of-range values are `InputError`s naming the key.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from crossview.errors import InputError


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class PairRankingConfig(_Section):
    """Pair matchability model (seed 3.1, ref [23]): each term is a score in [0, 1]."""

    top_k: int = Field(5, ge=1, le=100, description="stereo pairs kept (seed: top five)")
    best_intersection_deg: float = Field(15.0, gt=0, le=60)
    min_intersection_deg: float = Field(3.0, ge=0, le=60)
    max_intersection_deg: float = Field(40.0, gt=0, le=90)
    sun_angle_sigma_deg: float = Field(10.0, gt=0)
    time_sigma_days: float = Field(365.0, gt=0)
    max_off_nadir_deg: float = Field(40.0, gt=0, le=60)


class SgmConfig(_Section):
    census_window: int = Field(7, ge=3, le=15, description="odd window side of the census cost")
    paths: Literal[8, 16] = 8
    p1: float = Field(10.0, gt=0, description="penalty for |d - d'| = 1")
    p2: float = Field(120.0, gt=0, description="penalty for larger disparity jumps")
    pyramid_levels: int = Field(3, ge=1, le=8, description="hierarchical SGM levels (coarse to fine)")
    lr_max_diff_px: float = Field(1.0, ge=0, description="left-right consistency tolerance")
    lr_check: Literal["volume", "independent"] = Field(
        "independent", description="left-right check against the right disparities read from the same summed volume, "
        "or against a second matching with the right image as reference (twice the time)")
    subpixel: bool = True
    tile_size_px: int = Field(1024, ge=128, le=8192)
    tile_overlap_px: int = Field(64, ge=0, le=1024)
    disparity_margin_px: float = Field(8.0, ge=0)
    census_smooth_px: float = Field(0.0, ge=0, le=5, description="Gaussian sigma applied before the census transform")
    p2_gamma: float = Field(6.0, ge=0, description="P2 shrinks across edges: P2 * g / (g + |dI|) on 0..255; 0 = fixed P2")
    subpixel_method: Literal["parabola", "equiangular"] = "equiangular"
    level_margin_px: float = Field(3.0, ge=0, description="+- search margin around the upsampled coarser disparity")
    speckle_size_px: int = Field(50, ge=0, description="max area of a removed disparity speckle (full resolution); small, so tree crowns survive")
    speckle_diff_px: float = Field(1.0, gt=0, description="max disparity step inside one speckle region")


class FusionConfig(_Section):
    method: Literal["adaptive", "median"] = "adaptive"
    window_px: int = Field(5, ge=1, le=51, description="neighbourhood of the ortho-guided fusion")
    color_sigma: float = Field(12.0, gt=0, description="ortho colour similarity scale (DN)")
    height_sigma_m: float = Field(1.0, gt=0)
    min_support: int = Field(2, ge=1, description="pair DSMs that must agree for a cell")
    photo_consistency: bool = Field(True, description="multi-view NCC picks among disagreeing pair heights")
    min_ncc: float = Field(0.2, ge=-1, le=1, description="a cell's best height scoring below this is dropped")
    edge_radius_cells: int = Field(6, ge=0, le=50, description="cells this close to a height step test the "
                                   "neighbourhood's low and high surfaces too")
    fill_holes: bool = Field(True, description="fill the fused DSM's enclosed holes from the lowest surface "
                             "around them (occluded ground); dsm_fill_mask.tif marks those cells")
    fill_max_distance_m: float = Field(100.0, gt=0, description="a hole is filled only from heights this close")


class SatelliteConfig(_Section):
    gsd_m: float | None = Field(None, gt=0, le=10, description="DSM/ortho cell size; default: the images' GSD")
    height_range_m: tuple[float, float] | None = Field(None, description="scene height range; default: from RPC + tie points")
    rpc_bias: Literal["shift", "affine"] = "shift"
    tie_points_max: int = Field(4000, ge=50)
    coregister_search_m: float = Field(5.0, ge=0, description="+- dx, dy search of the pair-DSM co-registration")
    pairs: PairRankingConfig = PairRankingConfig()
    sgm: SgmConfig = SgmConfig()
    fusion: FusionConfig = FusionConfig()
    ndvi_tree_threshold: float = Field(0.3, ge=-1, le=1)


class BundleConfig(_Section):
    local_window: int = Field(10, ge=2, le=200, description="keyframes in the local BA")
    full_every: int = Field(20, ge=1, description="full BA every N new keyframes")
    full_growth: float = Field(1.5, ge=1.0, description="... and only once the map has grown by this ratio "
                               "since the last one (COLMAP's ba_global_images_ratio): a full BA's cost grows "
                               "with the map, so a fixed interval makes the whole run quadratic; 1.5 halves "
                               "the medium drive's full BAs against 1.1 at an ATE of 1.06 vs 1.22 %")
    refine_focal: bool = True
    refine_principal_point: bool = True
    refine_distortion: bool = True
    loss: Literal["cauchy", "huber", "soft_l1", "trivial"] = "cauchy"
    loss_scale_px: float = Field(1.0, gt=0)
    gps_sigma_m: float = Field(5.0, gt=0, description="the GPS prior's standard deviation per keyframe "
                               "(ground.gps_prior)")
    local_intrinsics: bool = Field(False, description="the local BA also refines the intrinsics (its fixed "
                                   "keyframes cannot follow them, so off by default)")
    focal_min_rotation_deg: float = Field(15.0, ge=0, description="focal is refined once the keyframes' "
                                          "viewing directions span this much (forward motion alone cannot fix it)")
    local_iterations: int = Field(5, ge=1, description="5 iterations take a local BA's cost 94 % of the "
                                  "way 10 do; 5 instead of 10 left the medium drive's ATE and focal error as "
                                  "they were (0.139 / 0.87 % with the two caps below)")
    local_in_background: bool = Field(True, description="solve each keyframe's local BA in a worker "
                                      "process while the next frames are tracked, and apply it at the next "
                                      "keyframe (ORB-SLAM's local mapping; reproducible, the join point is "
                                      "fixed): medium pose estimation 8.3 -> 11.6 frames/s at ATE 0.205 / "
                                      "0.211 %, focal 0.13 / 0.28 % (off until 2026-12-22, when the final BA "
                                      "still dropped p1 p2 and its focal error was 1.05 % this way)")
    local_join_frames: int | None = Field(None, ge=1, description="with local_in_background: apply the BA "
                                          "this many frames after its keyframe (None: at the next keyframe)")
    full_iterations: int = Field(10, ge=1, description="a full BA while tracking")
    final_iterations: int = Field(15, ge=1, description="the full BA closing a segment (OPENCV; a third of it "
                                  "more when fx and fy split and the pixels are made square): past 15 iterations "
                                  "only low-parallax points still move, along their rays; 50 moved the small city's "
                                  "cameras by at most 8 mm more, for 3.6x the time")


class DenseGroundConfig(_Section):
    neighbours: int = Field(4, ge=1, le=20)
    max_image_size: int = Field(960, ge=64)
    consistency_views: int = Field(2, ge=1, description="views that must agree for a depth to be kept")
    consistency_rel_depth: float = Field(0.01, gt=0, lt=1)
    max_depth_m: float | None = Field(None, gt=0, description="dense points farther than this from their "
                                      "keyframe are dropped, when the ground frame is metric (camera height or "
                                      "GPS); null: none (the façades the registration needs are the far points)")
    downscale: int | None = Field(None, ge=1, le=8, description="depth maps on images reduced by this factor; "
                                  "default: the largest that keeps min_depth_image_px on the long side")
    min_depth_image_px: int = Field(480, ge=64, description="long side of the depth maps when downscale is unset")
    keyframe_step: int = Field(2, ge=1, description="a depth map for every n-th keyframe")
    planes: int = Field(48, ge=8, le=512, description="plane-sweep depth hypotheses")
    top_k: int = Field(2, ge=1, le=20, description="a pixel's matching score: the mean over its k best "
                       "neighbours (occlusion and leaving the view do not veto it)")
    sweep: list[Literal["fronto", "ground", "sides"]] = Field(
        ["fronto"], min_length=1, description="plane families swept: fronto-parallel, the ground, the walls "
        "along the viewing direction (Gallup et al. 2007)")
    slanted_planes: int = Field(24, ge=3, le=512, description="planes of each ground / side family")


class HeightScaleConfig(_Section):
    """Scale drift levelled by the camera's height above the road (ground/height_scale.py)."""

    enabled: bool = Field(True, description="vehicle video: each segment's scale is levelled so that the camera "
                          "stays at one height above the road plane under it; the final BA holds the keyframes "
                          "there. Off for hand-held video")
    camera_height_m: float | None = Field(None, gt=0, description="the camera's height above the road, which makes "
                                          "the ground frame metric; unset: registration.camera_height_m")
    window_keyframes: int = Field(41, ge=3, description="running median of the per-keyframe heights")
    min_coverage: float = Field(0.5, ge=0, le=1, description="keyframes with a road plane needed to level a "
                                "segment")
    prior_sigma: float = Field(0.5, gt=0, description="the final BA's position prior per keyframe, in camera "
                               "heights")


class GroundConfig(_Section):
    mode: Literal["auto", "video", "stills"] = Field("auto", description="video: the tracker; stills: incremental "
                                                     "SfM of wide-baseline photographs; auto: stills for a frames "
                                                     "folder of at most stills_max_images images")
    stills_max_images: int = Field(60, ge=2, description="auto mode: a frames folder this small is photographs")
    stills_features: int = Field(8000, ge=100, description="SIFT features per photograph (stills mode)")
    frame_stride: int = Field(1, ge=1, description="use every n-th video frame")
    max_frames: int | None = Field(None, ge=2)
    features: Literal["orb"] = Field("orb", description="the video tracker's features (stills mode and the "
                                     "pycolmap baseline use SIFT)")
    n_features: int = Field(3000, ge=100)
    focal_guess_px: float | None = Field(None, gt=0, description="default: EXIF, else 0.5 x image width (90 deg HFOV)")
    init_min_parallax_deg: float = Field(1.0, gt=0)
    triangulation_min_parallax_deg: float = Field(0.02, ge=0, le=10, description="new map points need this "
                                                  "ray angle; a high gate keeps the points whose noise made the angle "
                                                  "larger, i.e. too near, and the scale shrinks")
    triangulation_keyframes: list[Annotated[int, Field(ge=1)]] = Field(
        [2, 1], min_length=1, description="new points are triangulated against the keyframes this many "
        "back, the widest baseline first (8, 4, 2, 1 collapsed the small city's scale at its sharp corner)")
    flow_refine: bool = Field(True, description="matched keypoints refined by Lucas-Kanade flow from the "
                              "previous frame: one consistent offset per track instead of fresh detector noise")
    flow_extend: bool = Field(True, description="map points the detector lost are followed by the same flow "
                              "and kept as keypoints (longer tracks)")
    flow_track: bool = Field(True, description="frames that cannot become keyframes (keyframe_min_gap) are "
                             "posed on the previous frame's points followed by optical flow, without features; a "
                             "frame the flow does not hold takes the descriptor path")
    search_window_px: float = Field(20.0, gt=0, description="projection-guided search radius")
    min_tracked: int = Field(50, ge=6, description="below this a frame falls back to PnP-RANSAC")
    keyframe_min_ratio: float = Field(0.9, gt=0, le=1, description="new keyframe when tracked/ref below this")
    keyframe_min_gap: int = Field(5, ge=1, description="frames between keyframes at least (unless tracking fails)")
    keyframe_max_gap: int = Field(10, ge=2, description="new keyframe at the latest after this many frames")
    sharp_turn_deg: float = Field(6.0, gt=0, description="frame-to-frame rotation above which tracking is "
                                  "bridged by dead reckoning and a new segment starts")
    bridge_max_frames: int = Field(60, ge=0, description="after a loss, frames dead-reckoned (frame-to-frame "
                                   "rotation, constant speed) until a new segment links on")
    ransac_px: float = Field(2.0, gt=0)
    gps_prior: bool = Field(True, description="with inputs/ground/gps.csv: each segment is aligned to the fixes "
                            "and its final BA holds the keyframes to them (bundle.gps_sigma_m); the ground "
                            "frame is then UTM minus an origin (report.json: gps). The ground bench runs "
                            "without GPS")
    bundle: BundleConfig = BundleConfig()
    height_scale: HeightScaleConfig = HeightScaleConfig()
    dense: DenseGroundConfig = DenseGroundConfig()


class RegistrationConfig(_Section):
    """Cross-view registration, seed section 3.3."""

    tophat_size_m: float = Field(60.0, gt=0, description="white top-hat element: the largest expected building")
    min_building_height_m: float = Field(2.5, gt=0)
    min_building_area_m2: float = Field(40.0, ge=0)
    ndvi_tree_threshold: float = Field(0.3, ge=-1, le=1)
    normal_k: int = Field(16, ge=4, le=200, description="neighbours of the PCA normals")
    vertical_tolerance_deg: float = Field(15.0, gt=0, lt=90)
    grid_m: float = Field(0.5, gt=0, description="cell of the horizontal projection")
    min_segment_points: int = Field(200, ge=1, description="ground segments smaller than this are dropped")
    camera_height_m: float = Field(2.0, gt=0, description="metric scale without GPS")
    scale_tolerance: float = Field(0.1, ge=0, lt=1, description="+- residual scale searched")
    rotation_step_deg: float = Field(3.0, gt=0, le=45, description="seed 3.3.2: 3 deg")
    group_size: int = Field(10, ge=1, description="seed 3.3.2: c")
    radius_fraction: float = Field(0.1, gt=0, le=1, description="seed 3.3.2: 1/10 of the trajectory")
    max_mean_error_m: float = Field(2.0, gt=0, description="seed 3.3.2: 2 m")
    side_offset_m: float = Field(2.0, gt=0, description="a hypothesis must put open ground this far in front "
                                 "of a façade (toward its cameras) and building this far behind it")
    side_min_agreement: float = Field(0.5, ge=0, le=1, description="share of a façade's samples that must pass "
                                      "that test; 0 turns it off")
    min_matched_segments: int = Field(3, ge=1, description="fewer matched façade segments do not fix the "
                                      "registration: with GPS, the GPS track refined by ICP is used instead")
    gps_agreement_m: float = Field(3.5, gt=0, description="with gps.csv: a boundary result farther (RMS, "
                                   "horizontal) from the GPS track is replaced by the GPS track refined by ICP. "
                                   "Medium: the bench's boundary result 2.82 m from the fixes puts the cameras "
                                   "0.24 m from the truth; the real chain's 3.73 m, 3.89 m (GPS + ICP + road "
                                   "match: 1.17 m); 8 m until 2026-12-22")
    gps_search_radius_m: float = Field(15.0, gt=0, description="with gps.csv: a segment is searched only this "
                                       "close to where the GPS track puts it (fix error + drift)")
    gps_max_rotation_deg: float = Field(10.0, gt=0, le=180, description="with gps.csv: rotations searched "
                                        "around the GPS track's heading")
    k_adjacent: int = Field(3, ge=1, description="Eq. 2: k adjacent segments")
    d_th_m: float = Field(1.0, gt=0, description="Eq. 2: d_th")
    theta_th_deg: float = Field(10.0, gt=0, description="Eq. 3: 10 deg")
    t_th_m: float = Field(100.0, gt=0, description="Eq. 3: 100 m")
    p1_factor: float = Field(2.0, ge=0, description="Eq. 4: p1 = 2h")
    h_fraction: float = Field(0.01, gt=0, description="Eq. 4: h = boundary points / 100")
    pose_prior_sigma_m: float = Field(0.5, gt=0, description="pose-refinement BA prior")
    icp_baseline: bool = True
    road_match: bool = Field(True, description="refine the cameras' plan position by matching the road they filmed "
                             "against the orthophoto (needs the frames and satellite/pan_ortho.tif or ortho.tif)")
    road_window_m: float = Field(60.0, gt=0, description="path length of one road mosaic (first pass)")
    road_passes: int = Field(2, ge=1, le=5, description="road-match passes, each on the previous one's poses with "
                             "2/3 of its window and 5/8 of its search range")
    road_search_m: float = Field(4.0, gt=0, le=20, description="+- plan shift searched per mosaic")
    road_min_ncc: float = Field(0.3, ge=-1, le=1, description="a mosaic's correlation peak below this is not used")
    road_frame_stride: int = Field(3, ge=1, description="every n-th trajectory row is projected onto the road")
    road_prior_boundary_m: float = Field(0.3, gt=0, description="expected plan error of a building-boundary "
                                         "answer: the road match's weight against it")
    road_prior_other_m: float = Field(2.0, gt=0, description="the same for the GPS + ICP and weak boundary answers")
    road_heights: bool = Field(True, description="after the road match, each camera camera_height_m above the "
                               "DSM's road under it")
    road_height_sigma_m: float = Field(25.0, gt=0, description="arc-length scale of the smoothed road heights")
    blend_sigma_m: float = Field(25.0, gt=0, description="arc-length scale of the per-camera transform blend")
    refit_rounds: int = Field(2, ge=1, le=10, description="re-fits of every segment from the path warp")
    anchor_max_error_m: float = Field(1.0, gt=0, description="mean boundary distance above which a segment is no anchor")
    warp_node_spacing_m: float = Field(10.0, gt=0, description="arc-length step of the per-camera warp's nodes")
    warp_smoothness: float = Field(100.0, ge=0, description="weight of the warp's second-difference prior "
                                   "(medium bench: 30 -> 100 took segments within 1 m / 2 deg from 85 to 97 %)")
    warp_points_per_segment: int = Field(200, ge=3, description="points of a segment in the warp fit")
    warp_error_floor_m: float = Field(0.1, gt=0, description="segment weight 1 / (mean error + this)")
    warp_icp_rounds: int = Field(3, ge=0, le=20, description="polishes of the warp on the distance map")
    anchor_max_shift_m: float = Field(3.0, gt=0, description="a segment disagreeing more with its neighbours is not an anchor")
    terrain_max_tophat_m: float = Field(1.5, gt=0, description="DSM cells this close to the opened DSM (and off buildings) are terrain")
    fusion_cell_m: float = Field(1.0, gt=0, description="voxel where ground points replace satellite points")
    ground_max_above_satellite_m: float | None = Field(
        1.0, ge=0, description="fused.las leaves out the ground points this far above every satellite height "
        "within ground_above_radius_m (space the satellite saw empty); null keeps them all")
    ground_above_radius_m: float = Field(1.0, ge=0, description="plan radius of that test (registration error)")
    carve_free_space: bool = Field(False, description="satellite points under which ground camera rays passed "
                                   "are lowered to the lowest such ray (or dropped over ground points); off: "
                                   "with the medium chain's 2.7 m registration error it made the combined DSM "
                                   "worse (docs/registration.md)")
    carve_margin_m: float = Field(1.5, ge=0, description="rays stop this short of their point (registration "
                                  "error must not cut into the roof behind a façade)")
    carve_tolerance_m: float = Field(1.0, ge=0, description="a ray must pass this far under the satellite surface")
    carve_min_rays: int = Field(2, ge=1, description="rays that must pass under a cell to carve it")
    icp_max_distance_m: float = Field(5.0, gt=0, description="ICP baseline: initial correspondence gate")
    icp_iterations: int = Field(30, ge=1, le=500)


class MeshConfig(_Section):
    merge_distance_m: float = Field(0.05, ge=0)
    satellite_grid_m: float | None = Field(None, gt=0, description="default: the DSM cell")
    sigma_m: float = Field(0.3, gt=0, description="soft-visibility depth scale")
    alpha_vis: float = Field(32.0, gt=0, description="weight of one ray (Labatut 2009)")
    satellite_ray_weight: float = Field(1.0, gt=0)
    satellite_sigma_m: float | None = Field(None, gt=0, description="vertical noise of the satellite points; "
                                            "default: estimated from the data")
    satellite_median_radius: int = Field(1, ge=0, le=5, description="satellite heights: median over this many "
                                         "grid cells around (0: none)")
    height_prior: float = Field(4.0, ge=0, description="height-field full/free prior, x alpha_vis (0: none)")
    height_margin_m: float | None = Field(None, gt=0, description="no height-field prior within this of the DSM; "
                                          "default: 3 x satellite sigma, at least a grid cell")
    height_radius_cells: int = Field(1, ge=0, le=10, description="min/max window of the height-field prior")
    wall_points: bool = Field(True, description="add points on the walls implied by satellite height jumps "
                              "over the height margin")
    wall_spacing_m: float | None = Field(None, gt=0, description="vertical spacing of the wall points; default: two grid cells")
    quality_lambda: float = Field(1.0, ge=0, description="surface-quality term weight")
    min_component_faces: int = Field(100, ge=0)
    max_edge_factor: float = Field(8.0, gt=1, description="drop faces with an edge over factor x median")
    wall_max_nz: float = Field(0.1, ge=0, le=1, description="long faces steeper than this |n_z| are kept (walls)")
    smoothing_iterations: int = Field(0, ge=0, le=100, description="Taubin smoothing passes after cleanup")
    tile_size_m: float = Field(150.0, gt=10, description="xy tile core side; bounds the memory of one task")
    tile_overlap_m: float = Field(10.0, ge=0)
    poisson_baseline: bool = True
    poisson_depth: int = Field(10, ge=5, le=14)


class TextureConfig(_Section):
    ortho_weight: float = Field(1.0, gt=0, description="data-term balance of the orthophoto (quality at its native grid)")
    ortho_upsample: int = Field(4, ge=1, le=32)
    up_facing_deg: float = Field(30.0, ge=0, le=90, description="faces this close to up default to the ortho")
    potts_weight: float = Field(10.0, ge=0)
    global_adjustment: bool = True
    local_poisson: bool = True
    atlas_size: int = Field(4096, ge=256, le=16384)
    glb: bool = True
    max_views: int = Field(400, ge=1, description="ground frames used at most (every n-th registered frame)")
    view_stride: int | None = Field(None, ge=1, description="use every n-th registered frame; default: from max_views")
    min_visible_fraction: float = Field(0.75, gt=0, le=1, description="a view is a candidate for a face it sees this much of")
    max_candidates: int = Field(8, ge=1, le=64, description="best views per face kept for the MRF")
    outlier_sigma: float = Field(30.0, gt=0, description="photo-consistency: colour scale (8-bit) of the mean-shift")
    adjustment_smoothness: float = Field(0.001, gt=0, description="global adjustment: weight of the in-patch smoothness")
    poisson_strip_px: int = Field(8, ge=2, le=256, description="width of the border strip of the local Poisson editing")
    max_face_edge_m: float | None = Field(4.0, gt=0, description="longer faces are split before texturing (None: never)")
    blend_views: int = Field(4, ge=1, le=16, description="texels inside a face: weighted mean of this many consistent "
                             "views (1: the selected view only, the base method)")
    blend_min_fraction: float = Field(0.9, gt=0, le=1, description="an extra blended view sees this much of the face")
    harmonise_exposure: bool = Field(True, description="bring every ground frame's texels to the exposure the "
                                     "frames seeing the face have on average (auto-exposure drift)")


class EvaluationConfig(_Section):
    mesh_tau_m: float = Field(0.5, gt=0)
    facade_tau_m: float = Field(0.25, gt=0)
    registration_tol_m: float = Field(1.0, gt=0)
    registration_tol_deg: float = Field(2.0, gt=0)


class ExecutorConfig(_Section):
    n_workers: int = Field(2, ge=1, le=512)
    threads_per_worker: int = Field(1, ge=1, le=64)
    memory_limit: str = "auto"
    retries: int = Field(2, ge=0, le=10, description="re-runs of a task whose worker died")
    overlap_stages: bool = Field(True, description="`crossview run`: a stage runs beside the next one when "
                                 "neither needs the other (satellite beside ground: the ground tracking "
                                 "keeps one core busy and leaves the other idle)")


class Config(_Section):
    satellite: SatelliteConfig = SatelliteConfig()
    ground: GroundConfig = GroundConfig()
    registration: RegistrationConfig = RegistrationConfig()
    mesh: MeshConfig = MeshConfig()
    texture: TextureConfig = TextureConfig()
    evaluation: EvaluationConfig = EvaluationConfig()
    executor: ExecutorConfig = ExecutorConfig()

    def section_hash(self, name: str) -> str:
        """Digest of one section: a stage is stale when its section changed."""
        data = getattr(self, name).model_dump(mode="json")
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def _first_error_line(err: ValidationError) -> str:
    e = err.errors()[0]
    key = ".".join(str(p) for p in e["loc"]) or "<root>"
    if e["type"] == "extra_forbidden":
        return f"unknown key '{key}'"
    got = e.get("input")
    shown = repr(got) if not isinstance(got, dict) else "a mapping"
    return f"key '{key}': {e['msg']} (got {shown})"


def parse_config(data: Any, source: str | Path = "config") -> Config:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise InputError("top level must be a mapping of sections", source)
    try:
        return Config.model_validate(data)
    except ValidationError as err:
        raise InputError(_first_error_line(err), source) from None


def load_config(path: str | Path) -> Config:
    """Read `config.yaml`; a missing file means all defaults."""
    path = Path(path)
    if not path.exists():
        return Config()
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise InputError(f"not valid YAML{where}", path) from None
    except UnicodeDecodeError:
        raise InputError("not a UTF-8 text file", path) from None
    return parse_config(data, path)


def dump_config(cfg: Config, only_changed: bool = True) -> str:
    data = cfg.model_dump(mode="json", exclude_defaults=only_changed)
    return yaml.safe_dump(data, sort_keys=False) if data else "{}\n"
