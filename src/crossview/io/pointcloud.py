"""Point clouds: the in-memory type, LAS/LAZ (with a visibility side file) and PLY.

LAS stores what other tools read: scaled int32 coordinates, 16-bit RGB, a WKT
CRS, and extra dimensions `source`, `normal_x/y/z` and `n_views`. The per-point
camera lists don't fit a fixed-width record, so they go in `<stem>.vis.npz`
beside it (CSR: offsets, ids). Both files carry the same random link token
(a LAS VLR and an npz field) so a side file left over from another write is
refused rather than silently attached to the wrong points.

PLY keeps xyz, rgb, normals and source, not visibility.
"""
from __future__ import annotations

import os
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from crossview.errors import InputError
from crossview.geometry.transforms import Sim3
from crossview.io.atomic import atomic_path

SOURCE_SATELLITE = 0
SOURCE_GROUND = 1

_LINK_VLR = ("crossview", 4201)


def _as_index(sel, n: int) -> np.ndarray:
    sel = np.asarray(sel)
    if sel.dtype == bool:
        if sel.shape != (n,):
            raise ValueError(f"mask has shape {sel.shape}, expected ({n},)")
        return np.flatnonzero(sel)
    return sel.astype(np.int64).ravel()


@dataclass(frozen=True, eq=False)
class Visibility:
    """Camera ids that see each point, as CSR: point i is seen by ids[offsets[i]:offsets[i+1]]."""

    offsets: np.ndarray
    ids: np.ndarray

    def __post_init__(self):
        off = np.ascontiguousarray(self.offsets, np.int64).ravel()
        ids = np.ascontiguousarray(self.ids, np.int32).ravel()
        if off.size == 0 or off[0] != 0 or off[-1] != ids.size or np.any(np.diff(off) < 0):
            raise ValueError("visibility offsets must start at 0, never decrease and end at len(ids)")
        object.__setattr__(self, "offsets", off)
        object.__setattr__(self, "ids", ids)

    def __len__(self) -> int:
        return self.offsets.size - 1

    @property
    def counts(self) -> np.ndarray:
        return np.diff(self.offsets)

    def views_of(self, i: int) -> np.ndarray:
        return self.ids[self.offsets[i]:self.offsets[i + 1]]

    @classmethod
    def from_lists(cls, lists: Sequence[Sequence[int]]) -> "Visibility":
        counts = np.fromiter((len(v) for v in lists), np.int64, count=len(lists))
        offsets = np.concatenate([[0], np.cumsum(counts)])
        ids = np.fromiter((i for v in lists for i in v), np.int32, count=int(offsets[-1]))
        return cls(offsets, ids)

    def subset(self, index) -> "Visibility":
        idx = _as_index(index, len(self))
        counts = self.counts[idx]
        offsets = np.concatenate([[0], np.cumsum(counts)])
        # Gather every selected run at once: run start, then 0..count-1 within it.
        starts = np.repeat(self.offsets[:-1][idx] - offsets[:-1], counts)
        return Visibility(offsets, self.ids[starts + np.arange(offsets[-1])])

    @classmethod
    def concat(cls, parts: Sequence["Visibility"]) -> "Visibility":
        ends = np.cumsum([0] + [p.ids.size for p in parts])
        offsets = np.concatenate([[0]] + [p.offsets[1:] + e for p, e in zip(parts, ends)])
        return cls(offsets, np.concatenate([p.ids for p in parts]) if parts else np.zeros(0, np.int32))


@dataclass(frozen=True, eq=False)
class PointCloud:
    xyz: np.ndarray
    rgb: np.ndarray | None = None
    normals: np.ndarray | None = None
    source: np.ndarray | None = None
    visibility: Visibility | None = None

    def __post_init__(self):
        xyz = np.ascontiguousarray(self.xyz, np.float64).reshape(-1, 3)
        object.__setattr__(self, "xyz", xyz)
        n = xyz.shape[0]
        for name, dtype, shape in (("rgb", np.uint8, (n, 3)), ("normals", np.float32, (n, 3)),
                                   ("source", np.uint8, (n,))):
            v = getattr(self, name)
            if v is None:
                continue
            v = np.asarray(v)
            if v.shape != shape:
                raise ValueError(f"{name} has shape {v.shape}, expected {shape}")
            object.__setattr__(self, name, np.ascontiguousarray(v, dtype))
        if self.visibility is not None and len(self.visibility) != n:
            raise ValueError(f"visibility covers {len(self.visibility)} points, cloud has {n}")

    def __len__(self) -> int:
        return self.xyz.shape[0]

    def subset(self, mask_or_index) -> "PointCloud":
        idx = _as_index(mask_or_index, len(self))
        pick = lambda a: None if a is None else a[idx]  # noqa: E731
        vis = None if self.visibility is None else self.visibility.subset(idx)
        return PointCloud(self.xyz[idx], pick(self.rgb), pick(self.normals), pick(self.source), vis)

    def concat(self, others: Iterable["PointCloud"]) -> "PointCloud":
        """This cloud followed by `others`. Camera ids are kept as they are, so they must
        already share one numbering. An attribute has to be present in all or none."""
        clouds = [self, *others]

        def join(name):
            have = [getattr(c, name) is not None for c in clouds]
            if not any(have):
                return None
            if not all(have):
                raise ValueError(f"cannot concatenate clouds with and without {name}")
            vals = [getattr(c, name) for c in clouds]
            return Visibility.concat(vals) if name == "visibility" else np.concatenate(vals)

        return PointCloud(np.concatenate([c.xyz for c in clouds]), join("rgb"), join("normals"),
                          join("source"), join("visibility"))

    def transformed(self, sim3: Sim3) -> "PointCloud":
        normals = None if self.normals is None else sim3.rotate(self.normals)
        return PointCloud(sim3.apply(self.xyz), self.rgb, normals, self.source, self.visibility)


# -- LAS / LAZ ---------------------------------------------------------------------------
def vis_path(las_path: str | Path) -> Path:
    p = Path(las_path)
    return p.with_name(p.stem + ".vis.npz")


def write_las(path: str | Path, cloud: PointCloud, *, crs_wkt: str | None = None,
              offset: Sequence[float] | None = None, scale: float = 0.001) -> Path:
    """LAS 1.4 (LAZ through lazrs when the suffix is .laz). Point format 7 when the
    cloud has colours, 6 (the same without RGB) otherwise, so a reader can tell
    "no colour" from black. The offset defaults to the floor of the minimum."""
    import laspy

    path = Path(path)
    xyz = cloud.xyz
    if offset is None:
        offset = np.floor(xyz.min(axis=0)) if len(cloud) else np.zeros(3)
    offset = np.asarray(offset, np.float64).reshape(3)
    if len(cloud):
        span = np.abs(np.concatenate([xyz.min(axis=0), xyz.max(axis=0)]) - np.tile(offset, 2)) / scale
        if span.max() >= 2**31 - 1:
            raise ValueError(f"coordinates span {span.max() * scale:.0f} m from the offset: too far for scale {scale}")

    header = laspy.LasHeader(point_format=7 if cloud.rgb is not None else 6, version="1.4")
    header.offsets = offset
    header.scales = np.full(3, scale)
    extra = []
    if cloud.source is not None:
        extra.append(laspy.ExtraBytesParams(name="source", type=np.uint8, description="0 satellite, 1 ground"))
    if cloud.normals is not None:
        extra += [laspy.ExtraBytesParams(name=f"normal_{a}", type=np.float32) for a in "xyz"]
    if cloud.visibility is not None:
        extra.append(laspy.ExtraBytesParams(name="n_views", type=np.uint16))
    if extra:
        header.add_extra_dims(extra)
    if crs_wkt is not None:
        import pyproj

        header.add_crs(pyproj.CRS.from_user_input(crs_wkt))

    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if cloud.rgb is not None:
        rgb16 = cloud.rgb.astype(np.uint16) * 257  # 0..255 -> 0..65535 exactly
        las.red, las.green, las.blue = rgb16[:, 0], rgb16[:, 1], rgb16[:, 2]
    if cloud.source is not None:
        las.source = cloud.source
    if cloud.normals is not None:
        las.normal_x, las.normal_y, las.normal_z = cloud.normals.T
    side = vis_path(path)
    if cloud.visibility is not None:
        las.n_views = np.minimum(cloud.visibility.counts, np.iinfo(np.uint16).max).astype(np.uint16)
        link = uuid.uuid4().bytes
        las.vlrs.append(laspy.VLR(user_id=_LINK_VLR[0], record_id=_LINK_VLR[1],
                                  description="crossview visibility link", record_data=link))
        # Side file first: a crash before the LAS lands leaves a token that matches nothing.
        with atomic_path(side) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, offsets=cloud.visibility.offsets, ids=cloud.visibility.ids,
                         n_points=np.int64(len(cloud)), link=np.frombuffer(link, np.uint8))
    else:
        side.unlink(missing_ok=True)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            las.write(f, do_compress=path.suffix.lower() == ".laz", laz_backend=laspy.LazBackend.Lazrs)
            f.flush()
            os.fsync(f.fileno())
    return path


def _open_las(path: Path):
    import laspy

    if not path.is_file():
        raise InputError("not a readable point cloud (no such file)", path)
    try:
        las = laspy.read(path, laz_backend=laspy.LazBackend.Lazrs)
    except (laspy.LaspyException, ValueError, RuntimeError, OSError, EOFError) as e:
        raise InputError(f"not a readable LAS/LAZ file ({_first_line(e)})", path) from e
    if len(las.points) != las.header.point_count:
        raise InputError(f"truncated LAS file ({len(las.points)} of {las.header.point_count} points)", path)
    return las


def read_las(path: str | Path) -> PointCloud:
    path = Path(path)
    las = _open_las(path)
    names = set(las.point_format.dimension_names)
    xyz = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    rgb = None
    if {"red", "green", "blue"} <= names:
        rgb16 = np.stack([np.asarray(las.red), np.asarray(las.green), np.asarray(las.blue)], axis=1)
        # Some writers put 8-bit values in the 16-bit fields; ours never do (v*257 > 255 for v > 0).
        rgb = rgb16.astype(np.uint8) if rgb16.size and rgb16.max() <= 255 else (rgb16 >> 8).astype(np.uint8)
    normals = None
    if {"normal_x", "normal_y", "normal_z"} <= names:
        normals = np.stack([np.asarray(las[f"normal_{a}"]) for a in "xyz"], axis=1)
    source = np.asarray(las.source) if "source" in names else None
    link = next((bytes(v.record_data) for v in las.vlrs
                 if (v.user_id, v.record_id) == _LINK_VLR), None)
    vis = _read_vis(vis_path(path), len(xyz), link)
    return PointCloud(xyz, rgb, normals, source, vis)


def read_las_crs(path: str | Path) -> str | None:
    """WKT of the CRS stored in a LAS/LAZ header (WKT or GeoTIFF keys), None if there is none."""
    import laspy

    path = Path(path)
    if not path.is_file():
        raise InputError("not a readable point cloud (no such file)", path)
    try:
        with laspy.open(path) as f:
            crs = f.header.parse_crs()
    except (laspy.LaspyException, ValueError, RuntimeError, OSError, EOFError) as e:
        raise InputError(f"not a readable LAS/LAZ file ({_first_line(e)})", path) from e
    return None if crs is None else crs.to_wkt()


def _read_vis(side: Path, n: int, link: bytes | None) -> Visibility | None:
    if not side.exists():
        return None
    try:
        with np.load(side) as z:
            offsets, ids, n_points = z["offsets"], z["ids"], int(z["n_points"])
            side_link = bytes(z["link"]) if "link" in z.files else None
    except (OSError, ValueError, KeyError, EOFError) as e:
        raise InputError(f"not a readable visibility file ({_first_line(e)})", side) from e
    if n_points != n or offsets.size != n + 1:
        raise InputError(f"visibility file has {n_points} points, the LAS has {n}", side)
    if link is not None and side_link is not None and link != side_link:
        raise InputError("visibility file belongs to another write of the LAS beside it", side)
    try:
        return Visibility(offsets, ids)
    except ValueError as e:
        raise InputError(f"corrupt visibility file ({e})", side) from e


def _first_line(e: Exception) -> str:
    text = str(e).strip().splitlines()
    return text[0] if text else type(e).__name__


# -- PLY ------------------------------------------------------------------------------------
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_PLY_NAMES = {"f8": "double", "f4": "float", "u1": "uchar"}


def write_ply(path: str | Path, cloud: PointCloud) -> Path:
    """Binary little-endian PLY: x y z (double), red green blue, nx ny nz, source when present."""
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if cloud.rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if cloud.normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if cloud.source is not None:
        fields.append(("source", "u1"))
    rec = np.empty(len(cloud), dtype=fields)
    for i, a in enumerate("xyz"):
        rec[a] = cloud.xyz[:, i]
    if cloud.rgb is not None:
        for i, a in enumerate(("red", "green", "blue")):
            rec[a] = cloud.rgb[:, i]
    if cloud.normals is not None:
        for i, a in enumerate(("nx", "ny", "nz")):
            rec[a] = cloud.normals[:, i]
    if cloud.source is not None:
        rec["source"] = cloud.source
    header = ["ply", "format binary_little_endian 1.0", "comment crossview point cloud",
              f"element vertex {len(cloud)}"]
    header += [f"property {_PLY_NAMES[np.dtype(t).str[1:]]} {name}" for name, t in fields]
    header.append("end_header")
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            f.write(rec.tobytes())
    return path


def _parse_ply_header(f, path: Path):
    if f.readline().strip() != b"ply":
        raise InputError("not a PLY file (no 'ply' magic)", path)
    fmt, elements = None, []
    for _ in range(10000):
        line = f.readline()
        if not line:
            raise InputError("truncated PLY header (no end_header)", path)
        tok = line.decode("ascii", "replace").split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "end_header":
            return fmt, elements
        if tok[0] == "format" and len(tok) >= 2:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) == 3:
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property" and elements:
            if tok[1] == "list":
                elements[-1][2].append(("list", tok[-1]))
            elif tok[1] in _PLY_TYPES and len(tok) == 3:
                elements[-1][2].append((_PLY_TYPES[tok[1]], tok[2]))
            else:
                raise InputError(f"bad PLY property line: {line.decode(errors='replace').strip()}", path)
        else:
            raise InputError(f"bad PLY header line: {line.decode(errors='replace').strip()}", path)
    raise InputError("PLY header too long", path)


def _read_vertices(path: Path) -> np.ndarray:
    if not path.is_file():
        raise InputError("not a readable point cloud (no such file)", path)
    with open(path, "rb") as f:
        try:
            fmt, elements = _parse_ply_header(f, path)
        except ValueError as e:
            raise InputError(f"bad PLY header ({e})", path) from e
        endian = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": None}
        if fmt not in endian:
            raise InputError(f"unsupported PLY format {fmt!r}", path)
        skip_bytes, skip_lines = 0, 0
        for name, count, props in elements:
            if name == "vertex":
                break
            if fmt != "ascii" and any(t == "list" for t, _ in props):
                raise InputError(f"PLY element {name!r} before the vertices has list properties", path)
            skip_bytes += count * sum(np.dtype(t).itemsize for t, _ in props)
            skip_lines += count
        else:
            raise InputError("PLY file has no vertex element", path)
        if any(t == "list" for t, _ in props):
            raise InputError("PLY vertex element has list properties", path)
        dtype = np.dtype([(n, (endian[fmt] or "<") + t) for t, n in props])
        if fmt == "ascii":
            for _ in range(skip_lines):
                f.readline()
            rows = [f.readline().split() for _ in range(count)]
            if count and (not rows[-1] or any(len(r) < len(props) for r in rows)):
                raise InputError(f"truncated PLY file (fewer than {count} vertex lines)", path)
            rec = np.empty(count, dtype)
            for j, (t, n) in enumerate(props):
                rec[n] = np.array([r[j] for r in rows], dtype=np.float64 if t[0] == "f" else np.int64)
            return rec
        f.seek(skip_bytes, 1)
        rec = np.fromfile(f, dtype=dtype, count=count)
        if rec.size != count:
            raise InputError(f"truncated PLY file ({rec.size} of {count} vertices)", path)
        return rec


def _colour(rec: np.ndarray, names: Sequence[str]) -> np.ndarray:
    c = np.stack([rec[n] for n in names], axis=1)
    if np.issubdtype(c.dtype, np.floating):
        return np.clip(np.round(c * 255), 0, 255).astype(np.uint8)
    if c.dtype.itemsize > 1:
        return (c.astype(np.uint32) >> (8 * c.dtype.itemsize - 8)).astype(np.uint8)
    return c.astype(np.uint8)


def read_ply(path: str | Path) -> PointCloud:
    """Vertices of any binary or ascii PLY (COLMAP's fused.ply included); faces are ignored."""
    path = Path(path)
    rec = _read_vertices(path)
    names = set(rec.dtype.names or ())
    if not {"x", "y", "z"} <= names:
        raise InputError("PLY vertices lack x, y, z", path)
    xyz = np.stack([rec[a].astype(np.float64) for a in "xyz"], axis=1)
    rgb = None
    for trio in (("red", "green", "blue"), ("diffuse_red", "diffuse_green", "diffuse_blue"), ("r", "g", "b")):
        if set(trio) <= names:
            rgb = _colour(rec, trio)
            break
    normals = np.stack([rec[a] for a in ("nx", "ny", "nz")], axis=1) if {"nx", "ny", "nz"} <= names else None
    source = rec["source"] if "source" in names else None
    return PointCloud(xyz, rgb, normals, source)

