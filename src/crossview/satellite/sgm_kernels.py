"""Numba kernels of semi-global matching over per-pixel disparity ranges.

Volumes are flat: pixel (y, x) owns `width[y, x]` consecutive entries from
`start[y, x]` for disparities `lo[y, x] + k` (row-major, so one image row is one
contiguous slice). Widths are multiples of VEC (32) so every inner step is one
32 x int16 SIMD chunk. Path costs are kept only for
the rows a path still needs (ring buffers), so memory is the cost volume
(uint8) + the summed volume (uint16) + O(rows * paths).

Between neighbours with different ranges the predecessor's path costs are read
shifted into the current pixel's range; every stored range is framed by G guard
cells of +inf, so a shift of up to G needs no copy, and a disparity the
predecessor did not evaluate can only be reached with the P2 jump (as in tSGM).
"""
from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

VEC = 32
_G = 8  # +inf guard cells between stored ranges (shared by neighbours)
_BIG = 16000  # "+inf" path cost; int16 lanes, and BIG + P1 must not overflow

# forward-pass directions (dx, dy): predecessor = p - (dx, dy); the backward pass
# uses the opposite directions with a reversed scan
DIRS_8 = np.array([[1, 0], [1, 1], [0, 1], [-1, 1]], np.int64)
DIRS_16 = np.array([[1, 0], [1, 1], [0, 1], [-1, 1], [2, 1], [1, 2], [-1, 2], [-2, 1]], np.int64)

# Explicit SIMD (32 x int16 = one AVX-512 register): LLVM cannot prove the path
# buffers, the cost and the summed volume do not alias, so it will not
# vectorise these short per-pixel loops by itself; the intrinsics emit the
# vector code directly.
_I16 = ir.IntType(16)
_I32 = ir.IntType(32)
_I64 = ir.IntType(64)
_V16 = ir.VectorType(_I16, VEC)
_V8 = ir.VectorType(ir.IntType(8), VEC)
_VI32 = ir.VectorType(_I32, VEC)


def _splat(builder, val, vty=_V16):
    undef = ir.Constant(vty, ir.Undefined)
    v = builder.insert_element(undef, val, ir.Constant(_I32, 0))
    return builder.shuffle_vector(v, undef, ir.Constant(_VI32, [0] * VEC))


def _vmin(builder, a, b, signed=True):
    cmp = builder.icmp_signed if signed else builder.icmp_unsigned
    return builder.select(cmp("<", a, b), a, b)


def _hmin(builder, x, signed=True):
    n = VEC
    while n > 1:
        n //= 2
        x = _vmin(builder, x, builder.shuffle_vector(
            x, x, ir.Constant(_VI32, [i + n if i < n else i for i in range(VEC)])), signed)
    return builder.extract_element(x, ir.Constant(_I32, 0))


def _vptr(builder, data, off, vty):
    return builder.bitcast(builder.gep(data, [off]), vty.as_pointer())


def _vload(builder, data, off, vty):
    return builder.load(_vptr(builder, data, off, vty), align=1)


@intrinsic
def _path_chunk(typingctx, lbuf, src, dst, cost, total, coff, p1, pe, mq):
    """VEC disparities of one path step, L = C + min(Lq[d], Lq[d +- 1] + P1, pe) - mq
    with lbuf[src + i] = Lq[d_i - 1] and pe = P2 + mq (mq = min Lq). Stores L at
    lbuf[dst], adds it to total[coff], returns min L."""
    sig = types.int32(lbuf, types.int64, types.int64, cost, total, types.int64, types.int32, types.int32, types.int32)

    def codegen(context, builder, signature, args):
        lb, s, d, cs, tt, co, vp1, vpe, vmq = args
        la = context.make_array(signature.args[0])(context, builder, lb).data
        ca = context.make_array(signature.args[3])(context, builder, cs).data
        ta = context.make_array(signature.args[4])(context, builder, tt).data
        a = _vload(builder, la, s, _V16)
        b = _vload(builder, la, builder.add(s, ir.Constant(_I64, 1)), _V16)
        c = _vload(builder, la, builder.add(s, ir.Constant(_I64, 2)), _V16)
        t = builder.add(_vmin(builder, a, c), _splat(builder, builder.trunc(vp1, _I16)))
        t = _vmin(builder, _vmin(builder, t, b), _splat(builder, builder.trunc(vpe, _I16)))
        cv = builder.zext(_vload(builder, ca, co, _V8), _V16)
        v = builder.sub(builder.add(t, cv), _splat(builder, builder.trunc(vmq, _I16)))
        builder.store(v, _vptr(builder, la, d, _V16), align=1)
        tp = _vptr(builder, ta, co, _V16)
        builder.store(builder.add(builder.load(tp, align=1), v), tp, align=1)
        # path costs are >= 0: unsigned reduce lets x86 finish with phminposuw
        red = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(_I16, [_V16]), "llvm.vector.reduce.umin.v32i16")
        return builder.zext(builder.call(red, [v]), _I32)

    return sig, codegen


_VG = ir.VectorType(_I16, _G)


@intrinsic
def _fill_guard(typingctx, buf, off, val):
    """buf[off:off + G] = val (int16 buffer)."""
    sig = types.void(buf, types.int64, types.int32)

    def codegen(context, builder, signature, args):
        b, o, v = args
        ba = context.make_array(signature.args[0])(context, builder, b).data
        undef = ir.Constant(_VG, ir.Undefined)
        vec = builder.insert_element(undef, builder.trunc(v, _I16), ir.Constant(_I32, 0))
        vec = builder.shuffle_vector(vec, undef, ir.Constant(ir.VectorType(_I32, _G), [0] * _G))
        builder.store(vec, _vptr(builder, ba, o, _VG), align=1)
        return context.get_dummy_value()

    return sig, codegen


@njit(cache=True, fastmath=True)
def aggregate(cost, lo, width, start, guide, dirs, p1, p2, p2_gamma, total_out):
    """Sum over 2 * len(dirs) paths of the SGM path costs into `total_out` (flat
    uint16, zeroed by the caller; widths multiples of VEC). P2 shrinks across
    intensity edges of `guide` (uint8): P2_eff = max(P1 + 1, P2 * gamma / (gamma + |dI|))."""
    h, w = lo.shape
    ndir = dirs.shape[0]
    maxrow = 1
    wmax = VEC
    for y in range(h):
        maxrow = max(maxrow, start[y, w - 1] + width[y, w - 1] - start[y, 0])
        for x in range(w):
            wmax = max(wmax, width[y, x])
    nslot = 2 if np.max(np.abs(dirs[:, 1])) <= 1 else 3  # rows a path looks back, + 1
    rowcap = maxrow + _G * (w + 1)
    scratch = ndir * nslot * rowcap
    # scratch after the ring buffers: an all-+inf run (path starts) and a re-indexing buffer
    lbuf = np.empty(scratch + 2 * (wmax + 2 * _G + 2), np.int16)
    big = np.int32(_BIG)
    inf_run = scratch
    tmp = scratch + wmax + 2 * _G + 2
    lbuf[inf_run:] = _BIG
    mbuf = np.empty(ndir * nslot * (w + 4), np.int32)
    p1 = np.int32(p1)
    # P2 by |dI| (0..255 guide), looked up instead of divided per pixel and path
    p2tab = np.empty(256, np.int32)
    for i in range(256):
        p2tab[i] = p2 if p2_gamma <= 0 else max(p1 + 1, int(p2 * p2_gamma / (p2_gamma + i)))
    dxs = np.empty(ndir, np.int64)
    dys = np.empty(ndir, np.int64)
    qs = np.empty(ndir, np.int64)  # ring slot of the predecessor row, per path
    # per-slot copies of the row's ranges with a 2-pixel frame of width 0: the
    # predecessor lookups are then branch-free L1 reads
    wf = w + 4
    rw = np.zeros(nslot * wf, np.int64)
    rlo = np.zeros(nslot * wf, np.int64)
    rg = np.zeros(nslot * wf, np.int64)
    roff = np.zeros(nslot * wf, np.int64)
    for pas in range(2):
        sgn = 1 if pas == 0 else -1
        for k in range(ndir):
            dxs[k] = sgn * dirs[k, 0]
            dys[k] = sgn * dirs[k, 1]
        rw[:] = 0
        for yi in range(h):
            y = yi if sgn == 1 else h - 1 - yi
            slot = y % nslot
            rs = start[y, 0]
            so = slot * wf + 2
            for x in range(w):
                rw[so + x] = width[y, x]
                rlo[so + x] = lo[y, x]
                rg[so + x] = guide[y, x]
                roff[so + x] = start[y, x] - rs + _G * (x + 1)
            for k in range(ndir):
                qs[k] = (y - dys[k] + nslot) % nslot
            for xi in range(w):
                x = xi if sgn == 1 else w - 1 - xi
                ip = so + x
                wp = rw[ip]
                if wp == 0:
                    continue
                sp = start[y, x]
                lp0 = rlo[ip]
                gp = rg[ip]
                op = roff[ip]
                nch = wp >> 5
                for k in range(ndir):
                    kb = k * nslot
                    base = (kb + slot) * rowcap + op
                    _fill_guard(lbuf, base - _G, big)
                    _fill_guard(lbuf, base + wp, big)
                    iq = qs[k] * wf + 2 + x - dxs[k]
                    wq = rw[iq]
                    if wq == 0:
                        src = inf_run
                        pe = np.int32(0)
                        mq = np.int32(0)
                    else:
                        qbase = (kb + qs[k]) * rowcap + roff[iq]
                        mq = mbuf[kb * wf + iq]
                        pe = p2tab[abs(gp - rg[iq])] + mq
                        delta = lp0 - rlo[iq]
                        if delta - 1 >= -_G and wp + delta < wq + _G:
                            src = qbase + delta - 1  # guards make out-of-range reads +inf
                        else:
                            src = tmp
                            for i in range(wp + 2):
                                lbuf[tmp + i] = _BIG
                            for i in range(max(0, 1 - delta), min(wp + 2, wq + 1 - delta)):
                                lbuf[tmp + i] = lbuf[qbase + i - 1 + delta]
                    m = big
                    for c in range(nch):
                        o = c << 5
                        m = min(m, _path_chunk(lbuf, src + o, base + o, cost, total_out, sp + o, p1, pe, mq))
                    mbuf[kb * wf + ip] = m


@intrinsic
def _wta_chunk(typingctx, total, s, best_r, disp_r, xr, d0, lane_lo, lane_hi):
    """Winner of VEC summed costs total[s:s + VEC] -> (min << 8) | lane, and the
    right-image scatter: where total < best_r[xr + i], best_r = total and
    disp_r[xr + i] = d0 + i (disparity of right pixel xr + i from this left pixel).
    Lanes outside [lane_lo, lane_hi] (range padding past d_min / d_max) never win."""
    sig = types.int64(total, types.int64, best_r, disp_r, types.int64, types.int64, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        tt, so, br, dr, xo, dd, l0, l1 = args
        ta = context.make_array(signature.args[0])(context, builder, tt).data
        ba = context.make_array(signature.args[2])(context, builder, br).data
        da = context.make_array(signature.args[3])(context, builder, dr).data
        v = _vload(builder, ta, so, _V16)
        iota16 = ir.Constant(_V16, list(range(VEC)))
        ok = builder.and_(builder.icmp_signed(">=", iota16, _splat(builder, builder.trunc(l0, _I16))),
                          builder.icmp_signed("<=", iota16, _splat(builder, builder.trunc(l1, _I16))))
        v = builder.select(ok, v, ir.Constant(_V16, [0xFFFF] * VEC))
        mn = _hmin(builder, v, signed=False)
        eq = builder.icmp_unsigned("==", v, _splat(builder, mn))
        bits = builder.bitcast(eq, _I32)
        cttz = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(_I32, [_I32, ir.IntType(1)]), "llvm.cttz.i32")
        lane = builder.call(cttz, [bits, ir.Constant(ir.IntType(1), 1)])
        bp = _vptr(builder, ba, xo, _V16)
        bv = builder.load(bp, align=1)
        upd = builder.icmp_unsigned("<", v, bv)
        builder.store(builder.select(upd, v, bv), bp, align=1)
        dp = _vptr(builder, da, xo, _VI32)
        dv = builder.load(dp, align=1)
        iota = ir.Constant(_VI32, list(range(VEC)))
        cand = builder.add(_splat(builder, builder.trunc(dd, _I32), _VI32), iota)
        builder.store(builder.select(upd, cand, dv), dp, align=1)
        out = builder.or_(builder.shl(builder.zext(mn, _I64), ir.Constant(_I64, 8)), builder.zext(lane, _I64))
        return out

    return sig, codegen


@intrinsic
def _min_outside(typingctx, total, s, lane_lo, lane_hi, valid_lo, valid_hi):
    """min of total[s + i] over lanes i outside [lane_lo, lane_hi] and inside
    [valid_lo, valid_hi]."""
    sig = types.int64(total, types.int64, types.int64, types.int64, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        tt, so, l0, l1, v0, v1 = args
        ta = context.make_array(signature.args[0])(context, builder, tt).data
        v = _vload(builder, ta, so, _V16)
        iota = ir.Constant(_V16, list(range(VEC)))

        def sp(x):
            return _splat(builder, builder.trunc(x, _I16))

        inside = builder.and_(builder.icmp_signed(">=", iota, sp(l0)), builder.icmp_signed("<=", iota, sp(l1)))
        inside = builder.or_(inside, builder.icmp_signed("<", iota, sp(v0)))
        inside = builder.or_(inside, builder.icmp_signed(">", iota, sp(v1)))
        v = builder.select(inside, ir.Constant(_V16, [0xFFFF] * VEC), v)
        return builder.zext(_hmin(builder, v, signed=False), _I64)

    return sig, codegen


@njit(cache=True, fastmath=True)
def winner_take_all(total, lo, width, start, mask_r, d_lo, d_hi, subpixel, equiangular):
    """Left disparity (float, NaN invalid), the winner margin (second best outside
    +-1 minus best) and the right-image integer disparity from the same volume
    (for the left-right check). Right-image candidates come from the left pixels
    x = xr - d whose range includes d."""
    h, w = lo.shape
    disp = np.full((h, w), np.nan, np.float32)
    dint = np.zeros((h, w), np.int32)
    margin = np.full((h, w), np.nan, np.float32)
    disp_r = np.full((h, w), -(1 << 30), np.int32)
    off = VEC  # ranges are clipped to the image up to the width padding
    for y in range(h):
        for x in range(w):
            off = max(off, width[y, x])
    best_r = np.empty(w + 2 * off, np.uint16)
    dr = np.empty(w + 2 * off, np.int32)
    for y in range(h):
        best_r[:] = 0xFFFF
        for x in range(w):
            n = width[y, x]
            if n == 0:
                continue
            s = start[y, x]
            d0 = lo[y, x]
            xr0 = x + d0 + off
            if xr0 < 0 or xr0 + n > w + 2 * off:
                continue
            bv = np.int64(1 << 30)
            bk = 0
            # valid lanes: d_lo <= d0 + k <= d_hi and x + d0 + k inside the right image
            k_lo = max(d_lo - d0, -x - d0)
            k_hi = min(d_hi - d0, w - 1 - x - d0)
            if k_hi < k_lo:
                continue
            for c in range(0, n, VEC):
                r = _wta_chunk(total, s + c, best_r, dr, xr0 + c, d0 + c,
                               max(-1, min(VEC, k_lo - c)), max(-1, min(VEC, k_hi - c)))
                if (r >> 8) < bv:
                    bv = r >> 8
                    bk = c + (r & 255)
            sec = np.int64(1 << 30)
            for c in range(0, n, VEC):
                sec = min(sec, _min_outside(total, s + c, bk - 1 - c, bk + 1 - c,
                                            max(-1, min(VEC, k_lo - c)), max(-1, min(VEC, k_hi - c))))
            dw = d0 + bk
            xw = x + dw
            # no distinct minimum (texture-less), or pinned at the edge of the searched
            # interval (the true minimum may lie outside it): no disparity
            if sec <= bv or dw <= d_lo or dw >= d_hi or xw < 0 or xw >= w or not mask_r[y, xw]:
                continue
            d = np.float32(dw)
            if subpixel and bk > k_lo and bk < k_hi:
                c0 = np.float32(total[s + bk - 1])
                c1 = np.float32(bv)
                c2 = np.float32(total[s + bk + 1])
                if equiangular:
                    den = np.float32(2.0) * max(c0 - c1, c2 - c1)
                else:
                    den = np.float32(2.0) * (c0 - np.float32(2.0) * c1 + c2)
                if den > 0:
                    d += (c0 - c2) / den
            disp[y, x] = d
            dint[y, x] = dw
            margin[y, x] = np.float32(sec - bv) if sec < 0xFFFF else np.float32(0.0)
        for xr in range(w):
            if best_r[xr + off] < 0xFFFF:
                disp_r[y, xr] = dr[xr + off]
    return disp, dint, margin, disp_r


@njit(cache=True)
def lr_check(disp, dint, disp_r, max_diff):
    """Invalidate left pixels whose right match does not point back within max_diff."""
    h, w = disp.shape
    for y in range(h):
        for x in range(w):
            if np.isnan(disp[y, x]):
                continue
            xr = x + dint[y, x]
            if xr < 0 or xr >= w or abs(disp_r[y, xr] - dint[y, x]) > max_diff:
                disp[y, x] = np.nan
