"""Writing the synthetic world into a workspace: the inputs a user would have
(satellite GeoTIFFs with RPC, video, GPS) and the truth only `evaluate` and `bench`
read (DSM, mesh, trajectory, intrinsics, footprints, true satellite projections)."""
from __future__ import annotations

import json
import numpy as np
from affine import Affine

from crossview.io.atomic import write_json, write_text
from crossview.io.raster import Raster, write_raster
from crossview.io.rpc_files import write_rpc_txt
from crossview.workspace import Workspace


def write_satellite_inputs(ws: Workspace, world, views, rendered) -> list[dict]:
    from crossview.synthetic.satellite_views import MS_FACTOR, fit_view_rpc

    out = []
    for vi, pan, ms in rendered:
        v = views[vi]
        rpc_pan, err_pan = fit_view_rpc(v, world.frame, world.bounds)
        rpc_ms, err_ms = fit_view_rpc(v, world.frame, world.bounds, scale=1 / MS_FACTOR)
        tags = {
            "ACQUISITION_DATETIME": v.acquired.strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
            "SUN_ELEVATION": f"{v.sun_elevation_deg:.3f}", "SUN_AZIMUTH": f"{v.sun_azimuth_deg:.3f}",
            "OFF_NADIR": f"{v.off_nadir_deg:.3f}", "SAT_AZIMUTH": f"{v.sat_azimuth_deg:.3f}",
            "SENSOR": "CROSSVIEW-SYNTH", "GSD_M": f"{v.gsd_m:.4f}",
        }
        write_raster(ws.satellite_inputs / f"{v.name}_PAN.tif",
                     Raster(pan, Affine.identity(), None, None, ("PAN",), {**tags, "BAND_TYPE": "PAN"}),
                     rpc=rpc_pan)
        write_raster(ws.satellite_inputs / f"{v.name}_MS.tif",
                     Raster(ms, Affine.identity(), None, None, ("R", "G", "B", "NIR"),
                            {**tags, "BAND_TYPE": "MS", "GSD_M": f"{v.gsd_m * MS_FACTOR:.4f}"}),
                     rpc=rpc_ms)
        # the bias-free RPC is truth: what a perfect relative orientation would recover
        true_rpc, _ = fit_view_rpc(v, world.frame, world.bounds, with_bias=False)
        write_rpc_txt(ws.truth("satellite") / f"{v.name}_PAN_RPC.TXT", true_rpc)
        out.append({"name": v.name, "size": [v.width, v.height], "rpc_fit_max_px": max(err_pan, err_ms),
                    "off_nadir_deg": round(v.off_nadir_deg, 2), "acquired": v.acquired.date().isoformat()})
    return out


def write_truth_dsm(ws: Workspace, world, grid, gsd: float) -> dict:
    xs, ys, z = grid
    o = world.frame.origin
    transform = Affine(gsd, 0, xs[0] - gsd / 2 + o[0], 0, -gsd, ys[0] + gsd / 2 + o[1])
    data = (z + o[2]).astype(np.float32)
    write_raster(ws.truth("dsm.tif"), Raster(data, transform, f"EPSG:{world.frame.epsg}", float("nan"),
                                             ("height",), {"SOURCE": "first return of vertical rays"}))
    return {"shape": list(data.shape), "gsd_m": gsd, "valid": float(np.isfinite(data).mean())}


def write_truth_scene(ws: Workspace, world, views) -> None:
    from crossview.io.mesh import Mesh, write_mesh

    from crossview.synthetic.render import RayCaster, exterior_faces

    v, f = world.mesh()
    # the reference surface is what can be seen from outside (hidden terrain under
    # buildings and sealed faces would count as "missed" by any reconstruction)
    keep = exterior_faces(RayCaster(v, f))
    write_mesh(ws.truth("mesh.ply"), Mesh(v, f[keep]))
    world.frame.save(ws.truth("frame.json"))
    write_json(ws.truth("satellite_views.json"), {"frame": world.frame.to_dict(),
                                                 "views": [v.to_dict() for v in views]})
    write_text(ws.truth("buildings.geojson"), json.dumps(_footprints_geojson(world)) + "\n")


def _footprints_geojson(world) -> dict:
    feats = []
    for b in world.city.buildings:
        rings = [np.asarray(b.footprint.exterior.coords)] + [np.asarray(r.coords) for r in b.footprint.interiors]
        coords = []
        for ring in rings:
            lon, lat, _ = world.frame.local_to_lonlath(np.c_[ring, np.zeros(len(ring))])
            coords.append(np.round(np.c_[lon, lat], 9).tolist())
        props = {"id": int(b.id)}
        for k in ("base_z", "height", "roof", "storeys"):
            if hasattr(b, k):
                val = getattr(b, k)
                props[k] = float(val) if isinstance(val, (int, float, np.floating)) else str(val)
        feats.append({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": coords}, "properties": props})
    return {"type": "FeatureCollection", "features": feats}


def write_drive_truth(ws: Workspace, world, drive, intrinsics, rng: np.random.Generator) -> None:
    from crossview.io.gps import GpsTrack, write_gps_csv
    from crossview.io.trajectory import write_tum

    write_tum(ws.truth("trajectory.tum"), drive.timestamps, [p.inverse() for p in drive.poses])
    write_json(ws.truth("intrinsics.json"), intrinsics.to_dict())
    # 1 Hz GPS: a slowly wandering bias (multipath, satellites changing) plus white noise
    t = np.arange(0, drive.timestamps[-1], 1.0)
    c = np.stack([np.interp(t, drive.timestamps, drive.centers[:, k]) for k in range(3)], axis=1)
    bias = np.cumsum(rng.normal(0, 0.4, (len(t), 3)), axis=0) * np.array([1, 1, 1.5])
    bias -= bias.mean(0)
    noisy = c + np.clip(bias, -4, 4) + rng.normal(0, 1.2, (len(t), 3))
    lon, lat, h = world.frame.local_to_lonlath(noisy)
    write_gps_csv(ws.gps_path, GpsTrack(t, lat, lon, h))


def write_config(ws: Workspace, scene: str) -> None:
    text = (f"# crossview synthetic city ({scene}).\n"
            "# Every key not set here takes its default (crossview/config.py).\n"
            "registration:\n  camera_height_m: 2.0   # the vehicle camera's height above the road\n")
    write_text(ws.config_path, text)
