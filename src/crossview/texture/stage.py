"""`crossview texture WS`: mesh/mesh.ply + registration/cameras + satellite/ortho.tif ->
texture/{model.obj, model.mtl, textures/*.png, model.glb, viewer.html, offset.json}.

Views: every n-th registered ground frame (at most `texture.max_views`), undistorted,
and the orthophoto as a parallel-projection view upsampled `ortho_upsample` times.
Frames are streamed from the video twice: once for visibility and the data term,
once to cut the patches of the views the MRF chose.
"""
from __future__ import annotations

import numpy as np

from crossview.colour import scale_8bit
from crossview.errors import InputError
from crossview.geometry.geodesy import LocalFrame
from crossview.geometry.pinhole import PinholeCamera
from crossview.io.colmap import read_colmap_model
from crossview.io.mesh import read_mesh
from crossview.prefetch import prefetch
from crossview.texture import export
from crossview.texture.subdivide import subdivide_long_faces
from crossview.texture.sources import iter_frames, read_ortho, select_ground_views
from crossview.texture.texturing import TextureParams, build_texture, select_views
from crossview.texture.exposure import harmonise
from crossview.texture.views import ORTHO, fit_colour_map, gradient_magnitude
from crossview.texture.visibility import Candidates, first_hits, observe

ORTHO_INDEX = 0
RAY_STEP = 2       # one visibility ray per 2 x 2 pixels: 4x faster, the data term still sums every pixel


def _read_inputs(ws):
    mesh_path = ws.mesh("mesh.ply")
    mesh = read_mesh(mesh_path)
    if not len(mesh.faces):
        raise InputError("the mesh has no faces", mesh_path)
    off = ws.mesh("offset.json")
    if not off.exists():
        raise InputError("missing: the UTM origin of the mesh's local frame", off)
    try:
        frame = LocalFrame.load(off)
    except (ValueError, KeyError) as e:
        raise InputError(f"not a local-frame file ({e.__class__.__name__})", off) from None
    cams = ws.registration("cameras")
    try:
        model = read_colmap_model(cams)
    except (OSError, ValueError) as e:
        raise InputError(f"not a readable COLMAP model ({e})", cams) from None
    return mesh, frame, model


def _ortho_to_8bit(img: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, float]:
    """A first 8-bit version (99.5th percentile at 230) before the fit to the ground colours."""
    ref = float(np.percentile(img[valid], 99.5)) if valid.any() else 1.0
    s = 230.0 / max(ref, 1e-9)
    return np.clip(img * s, 0, 255).astype(np.uint8), s


def texture_workspace(ws, params: TextureParams, cfg, rep, log) -> dict:
    """The whole stage into ws.texture(...); returns the counts."""
    from crossview.synthetic.render import RayCaster

    with rep.phase("read"):
        mesh, frame, model = _read_inputs(ws)
        gv = select_ground_views(model, frame, cfg.max_views, cfg.view_stride)
        if not gv.views and gv.broken:
            raise InputError(f"every camera is broken (first: {gv.broken[0]})", ws.registration("cameras"))
        ortho = read_ortho(ws.satellite("ortho.tif"), frame, cfg.ortho_upsample)
    views = [ortho.view] + gv.views
    kinds = [v.kind for v in views]
    V, F = mesh.vertices, mesh.faces
    if cfg.max_face_edge_m:
        V, F, _ = subdivide_long_faces(V, F, cfg.max_face_edge_m)
    caster = RayCaster(V, F)
    obs = []
    with rep.phase("visibility"):
        ortho8, _ = _ortho_to_8bit(ortho.image, ortho.valid)
        ids = first_hits(caster, ortho.view, 1)   # every upsampled pixel: small roof faces
        obs.append(observe(ORTHO_INDEX, ids, ortho8, gradient_magnitude(ortho8), ortho.valid, ortho.view, V, F))
        row = {fi: k + 1 for k, fi in enumerate(gv.frame_index)}

        def undistorted():
            for fi, rgb in iter_frames(ws, gv.frame_index):
                k = row[fi]
                und = gv.undistort[gv.camera_of[k - 1]]
                Kr = und.intrinsics
                if rgb.shape[:2] != (Kr.height, Kr.width):
                    raise InputError(f"frame {fi} is {rgb.shape[1]}x{rgb.shape[0]}, its camera "
                                     f"{Kr.width}x{Kr.height}", ws.ground_inputs)
                yield k, und(rgb), und.valid

        # the next frame is decoded and undistorted while this one is ray cast
        for k, img, valid in prefetch(undistorted()):
            ids = first_hits(caster, views[k], RAY_STEP)
            obs.append(observe(k, ids, img, gradient_magnitude(img), valid, views[k], V, F))
    cand = Candidates.concat(obs)
    if not len(cand):
        raise InputError("no face of the mesh is visible in any view (cameras and mesh in different places?)",
                         ws.mesh("mesh.ply"))
    expo = None
    if cfg.harmonise_exposure:
        with rep.phase("exposure"):
            is_ground = np.array([k != ORTHO for k in kinds], bool)
            expo = harmonise(cand, is_ground, F, len(V))
            g = is_ground[cand.view]
            # the outlier test and the orthophoto's fit then compare colours at one level
            cand.colour[g] = scale_8bit(cand.colour[g], expo.observation_factor(cand.face[g], cand.view[g]))
    with rep.phase("ortho_colours"):
        gain, offset = _fit_ortho_colours(cand)
        o = cand.view == ORTHO_INDEX
        cand.colour[o] = cand.colour[o] * gain + offset
        # upsampling f times multiplies a gradient integral by f (f^2 pixels, gradients / f):
        # the ortho's quality is counted at its native grid, then balanced by ortho_weight
        cand.quality[o] *= float(np.mean(np.abs(gain))) / cfg.ortho_upsample
    with rep.phase("selection"):
        sel = select_views(V, F, cand, kinds, params)
    if sel.counts["faces_textured"] == 0:
        raise InputError("no face passed the visibility tests of any view", ws.mesh("mesh.ply"))

    def images(labels):
        want = set(labels)
        if ORTHO_INDEX in want:
            img = np.clip(ortho8.astype(np.float32) * gain + offset, 0, 255).astype(np.uint8)
            yield ORTHO_INDEX, img, img, lambda X: ortho.view.project(X)[0]
        frames = [gv.frame_index[k - 1] for k in sorted(want - {ORTHO_INDEX})]

        def decoded():
            for fi, rgb in iter_frames(ws, frames):
                k = row[fi]
                und = gv.undistort[gv.camera_of[k - 1]]
                recorded = PinholeCamera(und.intrinsics, views[k].camera.pose)
                rgb = np.ascontiguousarray(rgb)     # sampled once per patch: copied here, off the main thread
                yield k, und(rgb), rgb, lambda X, c=recorded: c.project(X)[0]

        yield from prefetch(decoded())

    with rep.phase("patches_adjust_atlas"):
        tex = build_texture(V, F, sel, views, images, params, expo)
    with rep.phase("write"):
        out = ws.stage_dir("texture")
        (out / "textures").mkdir(parents=True, exist_ok=True)
        export.write_obj(out, tex.model)
        frame.save(ws.texture("offset.json"))
        extras = {"crossview_offset": {"epsg": frame.epsg, "origin": list(frame.origin)},
                  "frame": "local: x east, y north, z up (metres); UTM = local + origin"}
        if cfg.glb:
            export.write_glb(ws.texture("model.glb"), tex.model, extras)
            export.write_viewer(out, "model.glb")
        tri = V[F]
        nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
        np.savez_compressed(ws.texture("face_views.npz"), labels=sel.labelling.labels,
                            names=np.array([v.name for v in views]), centroid=tri.mean(axis=1).astype(np.float32),
                            normal_z=nrm[:, 2].astype(np.float32))
    counts = {"mesh_faces": int(len(mesh.faces)), "faces_after_split": int(len(F)),
              "views_ground_registered": gv.registered, "views_ground_used_for_visibility": len(gv.views),
              "view_stride": gv.stride,
              "views_broken": len(gv.broken), "broken": gv.broken[:20],
              "ortho_size": [ortho.view.width, ortho.view.height], "ortho_native_gsd_m": ortho.native_gsd,
              "ortho_gain": gain.tolist(), "ortho_offset": offset.tolist()}
    if expo is not None:
        e = expo.log_gain[np.isfinite(expo.log_gain)]
        counts["exposure_views"] = int(len(e))
        counts["exposure_gain_p5_p95"] = np.exp(np.percentile(e, [5, 95]) - np.median(e)).round(3).tolist() \
            if len(e) else []
    counts.update(sel.counts)
    counts.update(tex.counts)
    return counts


def _fit_ortho_colours(cand: Candidates) -> tuple[np.ndarray, np.ndarray]:
    """Map the orthophoto's colours onto the ground frames': faces seen by both."""
    o = cand.view == 0
    g = ~o & (cand.fraction >= 0.5)
    n = int(cand.face.max()) + 1
    w = np.bincount(cand.face[g], weights=cand.pixels[g], minlength=n)
    gcol = np.stack([np.bincount(cand.face[g], weights=cand.pixels[g] * cand.colour[g, c], minlength=n)
                     for c in range(3)], axis=1)
    fo = cand.face[o]
    both = w[fo] > 0
    if both.sum() < 20:
        return np.ones(3), np.zeros(3)
    dst = gcol[fo[both]] / w[fo[both], None]
    return fit_colour_map(cand.colour[o][both], dst, np.sqrt(cand.pixels[o][both]))


def run(ctx) -> None:
    import time

    cfg = ctx.cfg.texture
    cpu0 = time.process_time()
    counts = texture_workspace(ctx.ws, TextureParams.from_config(cfg), cfg, ctx.report, ctx.log)
    counts["cpu_time_s"] = round(time.process_time() - cpu0, 1)     # wall time is inflated by other load
    ctx.report.counts.update(counts)
    ctx.report.extra["views"] = (f"every {counts['view_stride']}th registered frame "
                                 f"({counts['views_ground_used_for_visibility']} of "
                                 f"{counts['views_ground_registered']}) plus the orthophoto")
