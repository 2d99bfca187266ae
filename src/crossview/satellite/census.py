"""Census transform and the Hamming matching cost over per-pixel disparity ranges.

A census code is one bit per window neighbour (neighbour darker than the centre),
so the cost is invariant to any monotonic radiometric change between the two
images (different dates, gains, sun). Windows larger than 64 bits are sampled
on a stride-2 grid (sparse census) so a code always fits one uint64 and the
Hamming distance is a single xor + popcount.
"""
from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic


_V64x32 = ir.VectorType(ir.IntType(64), 32)
_V8x32 = ir.VectorType(ir.IntType(8), 32)


@intrinsic
def _hamming32(typingctx, cost, s, row, bad, x0, code, cmax):
    """cost[s + i] = popcount(code ^ row[x0 + i]) or cmax where bad[x0 + i], i < 32:
    one vpopcntq pass instead of 32 scalar popcounts."""
    sig = types.void(cost, types.int64, row, bad, types.int64, types.uint64, types.int64)

    def codegen(context, builder, signature, args):
        ca, so, ra, ba, xo, cl, cm = args
        cd = context.make_array(signature.args[0])(context, builder, ca).data
        rd = context.make_array(signature.args[2])(context, builder, ra).data
        bd = context.make_array(signature.args[3])(context, builder, ba).data

        def vptr(data, off, vty):
            return builder.bitcast(builder.gep(data, [off]), vty.as_pointer())

        def splat(val, vty):
            undef = ir.Constant(vty, ir.Undefined)
            v = builder.insert_element(undef, val, ir.Constant(ir.IntType(32), 0))
            return builder.shuffle_vector(v, undef, ir.Constant(ir.VectorType(ir.IntType(32), 32), [0] * 32))

        codes = builder.load(vptr(rd, xo, _V64x32), align=1)
        x = builder.xor(codes, splat(cl, _V64x32))
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_V64x32, [_V64x32]), "llvm.ctpop.v32i64")
        pc = builder.trunc(builder.call(fn, [x]), _V8x32)
        bv = builder.load(vptr(bd, xo, _V8x32), align=1)
        isbad = builder.icmp_unsigned("!=", bv, ir.Constant(_V8x32, [0] * 32))
        out = builder.select(isbad, splat(builder.trunc(cm, ir.IntType(8)), _V8x32), pc)
        builder.store(out, vptr(cd, so, _V8x32), align=1)
        return context.get_dummy_value()

    return sig, codegen


def census_layout(window: int) -> tuple[int, int, int]:
    """(radius, stride, bits) of a square census window of side `window` (odd)."""
    if window % 2 == 0 or window < 3:
        raise ValueError(f"census window must be odd and >= 3, got {window}")
    r = window // 2
    stride = 1 if window * window - 1 <= 64 else 2
    n = len(range(-r, r + 1, stride))
    if n * n - 1 > 64:
        raise ValueError(f"census window {window} needs more than 64 bits")
    return r, stride, n * n - 1


@njit(cache=True)
def census_transform(img, r, stride):
    """uint64 census codes of a float32 image; borders replicate the edge pixels.
    Loops run neighbour-outer, column-inner so the compare/shift vectorises."""
    h, w = img.shape
    out = np.zeros((h, w), np.uint64)
    pad = np.empty(w + 2 * r, np.float32)
    one = np.uint64(1)
    for y in range(h):
        code = out[y]
        c = img[y]
        for dy in range(-r, r + 1, stride):
            yy = min(max(y + dy, 0), h - 1)
            row = img[yy]
            for x in range(w):
                pad[r + x] = row[x]
            for x in range(r):
                pad[x] = row[0]
                pad[w + r + x] = row[w - 1]
            for dx in range(-r, r + 1, stride):
                if dx == 0 and dy == 0:
                    continue
                nb = pad[r + dx:r + dx + w]
                for x in range(w):
                    code[x] = (code[x] << one) | (one if nb[x] < c[x] else np.uint64(0))
    return out


@njit(cache=True, fastmath=True)
def census_cost(code_l, code_r, mask_r, lo, width, start, d_lo, d_hi, cmax):
    """Flat uint8 cost volume: pixel (y, x) holds width[y, x] (a multiple of 32)
    costs for disparities lo[y, x] + k at start[y, x]. A candidate outside the
    right image, on a masked right pixel or outside [d_lo, d_hi] costs `cmax`."""
    h, w = lo.shape
    total = start[h - 1, w - 1] + width[h - 1, w - 1]
    cost = np.empty(total, np.uint8)
    # right codes of one row with a frame of sentinel pixels: out-of-image and
    # masked candidates both read the sentinel, keeping the inner loop branch-free
    pad = 16  # ranges are clipped to the image up to the width padding
    for y in range(h):
        for x in range(w):
            pad = max(pad, width[y, x])
    row = np.zeros(w + 2 * pad, np.uint64)
    bad = np.ones(w + 2 * pad, np.uint8)
    cm = np.uint8(cmax)
    for y in range(h):
        for x in range(w):
            row[pad + x] = code_r[y, x]
            bad[pad + x] = 0 if mask_r[y, x] else 1
        for x in range(w):
            n = width[y, x]
            if n == 0:
                continue
            s = start[y, x]
            d0 = lo[y, x]
            cl = code_l[y, x]
            x0 = pad + x + d0
            if x0 < 0 or x0 + n > row.size:
                for k in range(n):
                    cost[s + k] = cm
                continue
            for c in range(0, n, 32):
                _hamming32(cost, s + c, row, bad, x0 + c, cl, cmax)
            # disparities outside the searched interval (width padding)
            for k in range(max(0, d_hi - d0 + 1), n):
                cost[s + k] = cm
            for k in range(0, min(n, d_lo - d0)):
                cost[s + k] = cm
    return cost
