"""Structural check of a TIFF's byte layout: does everything the directories point at
lie inside the file?

GDAL writes the directory and the RPC tag block after the pixel data, so a file cut by
a few bytes still opens and reads, and the RPC tag simply vanishes ("no RPC"), and a
band-interleaved file cut in a later band reads band 1 fine. Checking every strip/tile
and every out-of-line tag value against the file size names the real problem.
"""
from __future__ import annotations

import struct
from pathlib import Path

# TIFF field type -> bytes per value (TIFF 6 + BigTIFF types)
_TYPE_SIZE = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8, 13: 4,
              16: 8, 17: 8, 18: 8}
_OFFSETS_BYTECOUNTS = ((273, 279), (324, 325))  # strips, tiles
_MAX_IFDS = 256                                  # overviews and masks; guards against loops


def _read_values(f, end: str, typ: int, count: int, raw: bytes, inline: int, off_fmt: str) -> list[int]:
    fmt = {3: "H", 4: "I", 16: "Q"}.get(typ)
    if fmt is None:
        return []
    size = _TYPE_SIZE[typ] * count
    if size <= inline:
        data = raw[:size]
    else:
        f.seek(struct.unpack(end + off_fmt, raw)[0])
        data = f.read(size)
        if len(data) < size:
            return []
    return list(struct.unpack(f"{end}{count}{fmt}", data))


def tiff_truncation(path: str | Path) -> str | None:
    """Why the TIFF at `path` is truncated or its layout broken, or None when it is whole
    (or not a TIFF: other formats, and layouts this check does not understand, are left
    to their readers)."""
    try:
        return _check(Path(path))
    except (struct.error, OverflowError, ValueError):
        return None


def _check(path: Path) -> str | None:
    fsize = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(16)
        if len(head) < 8 or head[:2] not in (b"II", b"MM"):
            return None
        end = "<" if head[:2] == b"II" else ">"
        magic = struct.unpack(end + "H", head[2:4])[0]
        if magic == 42:
            off_fmt, cnt_fmt, entry, inline = "I", "H", 12, 4
            ifd = struct.unpack(end + "I", head[4:8])[0]
        elif magic == 43 and len(head) >= 16:
            off_fmt, cnt_fmt, entry, inline = "Q", "Q", 20, 8
            ifd = struct.unpack(end + "Q", head[8:16])[0]
        else:
            return None
        seen: set[int] = set()
        n_ifd = 0
        while ifd:
            if ifd in seen or n_ifd >= _MAX_IFDS:
                return "directory chain loops"
            seen.add(ifd)
            n_ifd += 1
            cnt_size = struct.calcsize(cnt_fmt)
            if ifd + cnt_size > fsize:
                return f"directory {n_ifd} at byte {ifd} is past the end of the file ({fsize} bytes)"
            f.seek(ifd)
            n = struct.unpack(end + cnt_fmt, f.read(cnt_size))[0]
            body = f.read(n * entry + struct.calcsize(off_fmt))
            if len(body) < n * entry + struct.calcsize(off_fmt):
                return f"directory {n_ifd} is cut off at the end of the file ({fsize} bytes)"
            tags = {}
            for i in range(n):
                e = body[i * entry:(i + 1) * entry]
                tag, typ = struct.unpack(end + "HH", e[:4])
                count = struct.unpack(end + off_fmt, e[4:4 + struct.calcsize(off_fmt)])[0]
                raw = e[4 + struct.calcsize(off_fmt):]
                size = _TYPE_SIZE.get(typ, 1) * count
                if size > inline:
                    at = struct.unpack(end + off_fmt, raw)[0]
                    if at + size > fsize:
                        return (f"tag {tag} data (bytes {at}-{at + size}) is past the end of the file "
                                f"({fsize} bytes)")
                tags[tag] = (typ, count, raw)
            for off_tag, cnt_tag in _OFFSETS_BYTECOUNTS:
                if off_tag in tags and cnt_tag in tags:
                    offs = _read_values(f, end, *tags[off_tag], inline, off_fmt)
                    cnts = _read_values(f, end, *tags[cnt_tag], inline, off_fmt)
                    for o, c in zip(offs, cnts):
                        if o + c > fsize:
                            kind = "strip" if off_tag == 273 else "tile"
                            return f"{kind} data (bytes {o}-{o + c}) is past the end of the file ({fsize} bytes)"
            ifd = struct.unpack(end + off_fmt, body[n * entry:])[0]
    return None
