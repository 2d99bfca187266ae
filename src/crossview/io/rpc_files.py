"""RPC metadata from a satellite image: GeoTIFF RPC tags, or a sidecar beside it.

Sidecars tried, in order: `<stem>.RPB` (DigitalGlobe/Maxar), `<stem>_RPC.TXT`
(GDAL / Pleiades style `KEY: value` lines), `<stem>.XML` (DigitalGlobe product XML
with an <RPB> block). Names are matched case-insensitively.
"""
from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

from crossview.errors import InputError
from crossview.geometry.rpc import RPCModel

_RPB_KEYS = {
    "lineoffset": "LINE_OFF", "sampoffset": "SAMP_OFF", "latoffset": "LAT_OFF",
    "longoffset": "LONG_OFF", "heightoffset": "HEIGHT_OFF", "linescale": "LINE_SCALE",
    "sampscale": "SAMP_SCALE", "latscale": "LAT_SCALE", "longscale": "LONG_SCALE",
    "heightscale": "HEIGHT_SCALE", "linenumcoef": "LINE_NUM_COEFF", "linedencoef": "LINE_DEN_COEFF",
    "sampnumcoef": "SAMP_NUM_COEFF", "sampdencoef": "SAMP_DEN_COEFF",
}


def _sidecar(image: Path, suffixes: tuple[str, ...]) -> Path | None:
    if not image.parent.is_dir():
        return None
    wanted = {(image.stem + s).lower() for s in suffixes}
    for p in sorted(image.parent.iterdir()):
        if p.name.lower() in wanted:
            return p
    return None


def parse_rpb(text: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for key, val in re.findall(r"(\w+)\s*=\s*(\([^)]*\)|[^;]*);", text, flags=re.S):
        k = _RPB_KEYS.get(key.lower())
        if k:
            out[k] = " ".join(v for v in re.split(r"[\s,()]+", val) if v)
    return out


def parse_rpc_txt(text: str) -> dict[str, str]:
    out: dict[str, list[str] | str] = {}
    coeff: dict[str, dict[int, str]] = {}
    for line in text.splitlines():
        if ":" not in line:
            continue
        key, val = line.split(":", 1)
        key = key.strip().upper()
        tok = val.split()
        if not tok:
            continue
        m = re.fullmatch(r"(LINE_NUM|LINE_DEN|SAMP_NUM|SAMP_DEN)_COEFF_(\d+)", key)
        if m:
            coeff.setdefault(m.group(1) + "_COEFF", {})[int(m.group(2))] = tok[0]
        else:
            out[key] = tok[0]
    for k, d in coeff.items():
        out[k] = " ".join(d[i] for i in sorted(d))
    return out  # type: ignore[return-value]


def parse_dg_xml(text: str) -> dict[str, str]:
    root = ET.fromstring(text)
    rpb = root.find(".//RPB/IMAGE")
    if rpb is None:
        rpb = root.find(".//IMAGE")
    if rpb is None:
        return {}
    out = {}
    for child in rpb.iter():
        tag = child.tag.lower()
        if tag.endswith("list"):
            continue
        k = _RPB_KEYS.get(tag)
        if k and child.text and child.text.strip():
            out[k] = " ".join(child.text.split())
    return out


def read_rpc(image: str | Path) -> RPCModel:
    """The image's RPC model; `InputError` naming the file when there is none or it is broken."""
    import rasterio
    from rasterio.errors import RasterioIOError

    image = Path(image)
    if not image.exists():
        raise InputError("file not found", image)
    try:
        with rasterio.open(image) as src:
            tags = src.tags(ns="RPC")
    except RasterioIOError as err:
        raise InputError(f"not a readable raster ({_short(err)})", image) from None
    source = image
    if not tags:
        for suffixes, parser in (((".rpb",), parse_rpb), (("_rpc.txt", "_rpc.TXT"), parse_rpc_txt),
                                 ((".xml",), parse_dg_xml)):
            side = _sidecar(image, suffixes)
            if side is not None:
                try:
                    tags = parser(side.read_text(encoding="utf-8", errors="replace"))
                except ET.ParseError as err:
                    raise InputError(f"RPC sidecar is not valid XML ({err})", side) from None
                source = side
                if tags:
                    break
    if not tags:
        raise InputError("no RPC metadata (no GeoTIFF RPC tags, no .RPB/_RPC.TXT/.XML sidecar)", image)
    try:
        return RPCModel.from_dict(tags)
    except ValueError as err:
        raise InputError(f"invalid RPC metadata: {err}", source) from None


def write_rpc_txt(path: str | Path, rpc: RPCModel) -> Path:
    """GDAL-readable `_RPC.TXT` sidecar."""
    from crossview.io.atomic import write_text

    d = rpc.to_dict()
    lines = []
    for k in ("LINE_OFF", "SAMP_OFF", "LAT_OFF", "LONG_OFF", "HEIGHT_OFF",
              "LINE_SCALE", "SAMP_SCALE", "LAT_SCALE", "LONG_SCALE", "HEIGHT_SCALE"):
        lines.append(f"{k}: {d[k]}")
    for k in ("LINE_NUM_COEFF", "LINE_DEN_COEFF", "SAMP_NUM_COEFF", "SAMP_DEN_COEFF"):
        for i, v in enumerate(d[k].split(), 1):
            lines.append(f"{k}_{i}: {v}")
    return write_text(path, "\n".join(lines) + "\n")


def _short(err: Exception) -> str:
    s = str(err).splitlines()[0] if str(err) else err.__class__.__name__
    return s if len(s) < 160 else s[:157] + "..."
