"""The CPU segment test as native row loops: the same corners, in SIMD vectors.

Warp's CPU code for :func:`~spherefast_warp.kernels.fast.score_kernel` is scalar (about
4 ns per bilinear sample: one pixel at a time), while OpenCV's FAST tests 16-32 pixels per
instruction. Warp compiles CPU kernels with its bundled LLVM and ``-march=native``, and a
native function (:func:`warp.func_native`) may use clang's vector extensions, so
:func:`row_score_kernel` (one Warp thread per image row; CPU only) works on 16- and
32-lane vectors, for the layouts whose ring offsets are table integers (``uniform``,
``affine``, ``exact``; ``radial`` computes its rings in float32 in-kernel and keeps the
host pre-filter of :mod:`spherefast_warp.prefilter`):

1. A conservative compass test in bytes. A bilinear sample lies between the least and the
   greatest of its 2x2 source pixels, so ring point k can be brighter than ``c + t`` only
   where that greatest is, and every arc of ``n >= 9`` covers ``n // 4`` compass points
   (0, 4, 8, 12). A uniform ring tests the whole row this way, 32 pixels a step (~0.2 ns a
   pixel); a per-pixel ring tests each block of 16 pixels whose compass points share one
   integer offset (:func:`block_offsets`, built once per table, 2 B/px).
2. Blocks with a pixel left: the exact compass samples of every lane (16-lane vectors;
   per-pixel rings read contiguous bytes at the block table's shared integer offset, pick
   each lane's 2x2 out of the 3x3 contiguous reads when a block's integer offsets span two
   columns or rows, else read lane by lane), then for flagged
   lanes the other 12 samples, the bright / dark masks and run test as vectors, and the
   score (``best_arc``, window minima over register rotations) of the lanes that are
   corners.

Every step is a transcription of :func:`~spherefast_warp.kernels.fast.corner_test` on
:func:`~spherefast_warp.kernels.sampling.ring_sample`'s exact integers (the bilinear
formula rearranged to three multiplies, the same integer), and the pre-tests are necessary
conditions only, so the corners, scores, arc masks and their order are the per-pixel
kernel's, bit for bit (``tests/test_native_rows.py``, ``tests/test_cpu_prefilter.py``
and the golden tests). Outputs are the sparse path's: scores written for corners only (the
score image is all zero between frames; :func:`~spherefast_warp.kernels.corner_list.clear_scores`
resets it) and each corner of rows ``keep0 .. keep1 - 1`` appended as (pixel index, arc
mask) to the band's list, in row-major order, for
:func:`~spherefast_warp.kernels.corner_list.corner_nms_kernel`.

Arrays: the image, masks and score image with contiguous rows (the detector's are), the
table words contiguous. Hot loops are kept small on purpose: the block skip is a function
of its own, since LLVM otherwise strength-reduces every pointer of the loop body into the
skip loop (measured: 30 stack updates per skipped block).
"""

from __future__ import annotations

import functools

import numpy as np
import warp as wp

from .frame import FrameParams

#: Layouts the native loop reads (their ring offsets are table integers).
NATIVE_LAYOUTS = ("uniform", "affine", "exact")
_LAYOUT_CODE = {"uniform": 0, "exact": 1, "affine": 2}

#: Pixels per block of a row: the lanes the compiler's SIMD loops run over.
BLOCK = 16
#: Widest row whose compass flags a uniform ring computes in one pass (wider rows: per block).
ROWMAX = 8192

_SNIPPET = r"""
    // one image row y in blocks of B pixels (see the module doc)
    const int layout = LAYOUT_CODE;  // a literal: the other layouts' code folds away
    const int W = (int)img.shape[1];
    const int H = (int)img.shape[0];
    const long long pitch = (long long)img.strides[0];
    const unsigned char* I = (const unsigned char*)img.data;
    const unsigned char* mrow = (const unsigned char*)mask.data + (long long)mask.strides[0] * y;
    const unsigned char* frow = (const unsigned char*)frame_mask.data
        + (use_frame_mask ? (long long)frame_mask.strides[0] * y : 0);
    const int* L = (const int*)lut.data;
    // words per table row: 16 (exact) or 3 (affine), as a constant the compiler can use
    const int lpitch = layout == 2 ? 3 : 16;
    int* srow = (int*)((char*)scores.data + (long long)scores.strides[0] * y);
    int* list = (int*)corners.data;
    int* cnt = (int*)count.data;
    const unsigned char* crow = I + pitch * y;
    static const int COS_Q[16] = {RING_COS};
    static const int SIN_Q[16] = {RING_SIN};
    POINT_TYPES
    const int need = n >> 2;
    enum { B = BLOCK };
    // sampling.ring_sample's (gy (gx i00 + fx i01) + fy (gx i10 + fx i11) + 128) >> 8 with
    // gx = 256 - fx, gy = 256 - fy, rearranged to three multiplies (the same integer)
#define ROW_LERP(i0, i1, fx) (((int)(i0) << 8) + (fx) * ((int)(i1) - (int)(i0)))
#define BILINEAR(i00, i01, i10, i11, fx, fy) ((((ROW_LERP(i00, i01, fx)) << 8) \
    + (fy) * (ROW_LERP(i10, i11, fx) - ROW_LERP(i00, i01, fx)) + 128) >> 8)

    // the exact sample of (x, y) + (dxq, dyq) in 1/256 units (sampling.ring_sample; a zero
    // fraction's weight is 0, so reading that neighbour or not gives the same integer)
    auto sample_at = [&](int x, int dxq, int dyq) -> int {
        const int fx = dxq & 255, fy = dyq & 255;
        const unsigned char* r0 = I + pitch * (y + (dyq >> 8)) + x + (dxq >> 8);
        const unsigned char* r1 = r0 + (fy != 0 ? pitch : 0);
        const int ox = fx != 0 ? 1 : 0;
        return BILINEAR(r0[0], r0[ox], r1[0], r1[ox], fx, fy);
    };
    auto has_run = [&](int m) -> bool {  // fast.has_run
        int r = m | ((m & 0x7FFF) << 16);
        r &= r >> 1; r &= r >> 2; r &= r >> 4; r &= r >> (n - 8);
        return (r & 0xFFFF) != 0;
    };
    // fast.best_arc and the arc mask of fast.corner_test, for a pixel that has a run: window
    // minima / maxima of widths 2, 4, 8 and 8 + (n - 8) over the ring, in 16-lane vectors
    // rotated in registers (clang vector extensions)
    typedef int v16 __attribute__((ext_vector_type(16)));
    static_assert(B == 16, "the block code works on 16-lane vectors");
    auto score_of = [&](const int* dp, int bm, int dm, int& arc) -> int {
        v16 d;
        __builtin_memcpy(&d, dp, sizeof(d));
        v16 lo = __builtin_elementwise_min(d, ROT1(d)), hi = __builtin_elementwise_max(d, ROT1(d));
        lo = __builtin_elementwise_min(lo, ROT2(lo)); hi = __builtin_elementwise_max(hi, ROT2(hi));
        lo = __builtin_elementwise_min(lo, ROT4(lo)); hi = __builtin_elementwise_max(hi, ROT4(hi));
        v16 l2 = lo, h2 = hi;
        switch (n - 8) {
            ROT_CASES
        }
        const int best_b = __builtin_reduce_max(l2), best_d = -__builtin_reduce_min(h2);
        arc = best_b >= best_d ? bm : dm;
        return best_b > best_d ? best_b : best_d;
    };
    auto write = [&](int x, int s, int arc) {
        srow[x] = s;
        if (keep) { const int i = cnt[0]++; list[2 * i] = y * W + x; list[2 * i + 1] = arc; }
    };

    // ring point k's offset (1/256 px) around pixel x (sampling.ring_point), one pixel
    auto point = [&](int x, int k, int& dxq, int& dyq) {
        if (layout == 0) {
            dxq = (int)(short)(L[k] & 0xFFFF);
            dyq = L[k] >> 16;
        } else if (layout == 1) {
            const int q = L[lpitch * ((long long)y * W + x) + k];
            dxq = (int)(short)(q & 0xFFFF);
            dyq = q >> 16;
        } else {
            const int* w = L + lpitch * ((long long)y * W + x);
            dxq = (int)(short)(w[0] & 0xFFFF) + (((int)(short)(w[1] & 0xFFFF) * COS_Q[k]
                + (int)(short)(w[2] & 0xFFFF) * SIN_Q[k] + 8192) >> 14);
            dyq = (w[0] >> 16) + (((w[1] >> 16) * COS_Q[k] + (w[2] >> 16) * SIN_Q[k] + 8192) >> 14);
        }
    };
    // fast.corner_test's segment test and score from the 16 samples; writes a corner
    auto finish = [&](int x, const int* smp) {
        const int c = (int)crow[x] * 256, hi = c + tt, lo = c - tt;
        int d[16], bm = 0, dm = 0;
        for (int k = 0; k < 16; ++k) {
            d[k] = smp[k] - c;
            bm |= (smp[k] > hi) << k;
            dm |= (smp[k] < lo) << k;
        }
        if (!(has_run(bm) || has_run(dm))) return;
        int arc = 0;
        const int sc = score_of(d, bm, dm, arc);
        write(x, sc, arc);
    };
    auto test_pixel = [&](int x) {  // one tested pixel, every sample read on its own
        int smp[16];
        for (int k = 0; k < 16; ++k) {
            int dxq, dyq;
            point(x, k, dxq, dyq);
            smp[k] = sample_at(x, dxq, dyq);
        }
        finish(x, smp);
    };

    // a uniform ring's points: the two source rows and constant weights of each
    const unsigned char* u0[16];
    int uix[16], ufx[16], ufy[16], urow[16];
    if (layout == 0) {
        for (int k = 0; k < 16; ++k) {
            int dxq, dyq;
            point(0, k, dxq, dyq);
            const int y0 = y + (dyq >> 8);
            urow[k] = y0 >= 0 && y0 + 1 <= H - 1;
            u0[k] = I + pitch * (urow[k] ? y0 : 0);
            uix[k] = dxq >> 8;
            ufx[k] = dxq & 255;
            ufy[k] = dyq & 255;
        }
    }
    // per block: each lane's offsets of point k, the samples, the tested and flagged lanes
    int S[16][B];
    unsigned char T[B], F[B];
    // an affine block's words: t = (WX, WY), m0 = (WA, WB), m1 = (WC, WD), int16 halves
    v16 WX, WY, WA, WB, WC, WD;
    auto unpack_words = [&](int x0) {
        const int* q = L + 3 * ((long long)y * W + x0);
        int t[B], m0[B], m1[B];
        for (int l = 0; l < B; ++l) {
            t[l] = q[3 * l];
            m0[l] = q[3 * l + 1];
            m1[l] = q[3 * l + 2];
        }
        v16 vt, v0, v1;
        __builtin_memcpy(&vt, t, sizeof(vt));
        __builtin_memcpy(&v0, m0, sizeof(v0));
        __builtin_memcpy(&v1, m1, sizeof(v1));
        WX = (vt << 16) >> 16;
        WY = vt >> 16;
        WA = (v0 << 16) >> 16;
        WB = v0 >> 16;
        WC = (v1 << 16) >> 16;
        WD = v1 >> 16;
    };
    typedef unsigned char u8x16 __attribute__((ext_vector_type(16)));
    typedef signed char s8x16 __attribute__((ext_vector_type(16)));
    auto ld16 = [&](const unsigned char* p) -> u8x16 {
        u8x16 v;
        __builtin_memcpy(&v, p, sizeof(v));
        return v;
    };
    auto load16 = [&](const unsigned char* p) -> v16 {  // 16 bytes as int lanes
        u8x16 v;
        __builtin_memcpy(&v, p, sizeof(v));
        return __builtin_convertvector(v, v16);
    };
    auto pick = [&](v16 m, v16 a, v16 b) -> v16 { return (a & m) | (b & ~m); };  // m ? a : b
    const signed char* BO = 0;  // the block's entry of the block table (per-pixel rings)
    v16 TM;  // -1 in the tested lanes of the block
    int first = 0;  // the block's first tested lane
    // the samples of point k in every lane of the block at x0: contiguous reads (the
    // compiler's SIMD loop) where all lanes share the integer offset and the reads stay
    // in the image, else one tested lane at a time
    auto samples = [&](int x0, auto point_k) {
        typedef decltype(point_k) P;
        const int k = P::k;
        int* out = S[k];
        if (layout == 0) {
            const int xx = x0 + uix[k];
            if (urow[k] && xx >= 0 && xx + B <= W - 1) {
                const unsigned char* r0 = u0[k] + xx;
                const unsigned char* r1 = r0 + pitch;
                const int fx = ufx[k], fy = ufy[k];
                for (int l = 0; l < B; ++l)
                    out[l] = BILINEAR(r0[l], r0[l + 1], r1[l], r1[l + 1], fx, fy);
                return;
            }
            for (int l = 0; l < B; ++l) {
                int dxq, dyq;
                point(x0 + l, k, dxq, dyq);
                out[l] = T[l] ? sample_at(x0 + l, dxq, dyq) : 0;
            }
            return;
        }
        // per-pixel rings, in 16-lane vectors: each lane's (dx, dy) of point k, from the
        // 16 words (exact) or the block's unpacked affine words (P::c, P::s are literals:
        // 0 and +-16384 fold away)
        v16 dx, dy;
        if (layout == 1) {
            const int* q = L + lpitch * ((long long)y * W + x0) + k;
            int a[B], b[B];
            for (int l = 0; l < B; ++l) {
                a[l] = (int)(short)(q[l * lpitch] & 0xFFFF);
                b[l] = q[l * lpitch] >> 16;
            }
            __builtin_memcpy(&dx, a, sizeof(dx));
            __builtin_memcpy(&dy, b, sizeof(dy));
        } else {
            dx = WX + ((WA * (int)P::c + WC * (int)P::s + 8192) >> 14);
            dy = WY + ((WB * (int)P::c + WD * (int)P::s + 8192) >> 14);
        }
        // the tested lanes' integer offsets (the others take lane `first`'s: never used):
        // from the block table where all share one, else their range over the lanes
        const v16 fx = dx & 255, fy = dy & 255;
        v16 smp;
        v16 ix, iy;
        int ixl, ixh, iyl, iyh;
        if (BO[2 * k] != -128 && BO[2 * k + 1] != -128) {
            ixl = ixh = BO[2 * k];
            iyl = iyh = BO[2 * k + 1];
            ix = (v16)(0) + ixl;
            iy = (v16)(0) + iyl;
        } else {
            ix = pick(TM, dx >> 8, (v16)(0) + (dx[first] >> 8));
            iy = pick(TM, dy >> 8, (v16)(0) + (dy[first] >> 8));
            ixl = __builtin_reduce_min(ix); ixh = __builtin_reduce_max(ix);
            iyl = __builtin_reduce_min(iy); iyh = __builtin_reduce_max(iy);
        }
        const int yy = y + iyl, xx = x0 + ixl;
        if (ixh == ixl && iyh == iyl && yy >= 0 && yy + 1 <= H - 1 && xx >= 0
            && xx + B <= W - 1) {  // one integer offset: contiguous reads
            const unsigned char* ra = I + pitch * yy + xx;
            const v16 i00 = load16(ra), i01 = load16(ra + 1);
            const v16 i10 = load16(ra + pitch), i11 = load16(ra + pitch + 1);
            const v16 h0 = (i00 << 8) + fx * (i01 - i00), h1 = (i10 << 8) + fx * (i11 - i10);
            smp = ((h0 << 8) + fy * (h1 - h0) + 128) >> 8;
        } else if (ixh - ixl <= 1 && iyh - iyl <= 1 && yy >= 0 && yy + 2 <= H - 1 && xx >= 0
                   && xx + B + 1 <= W - 1) {
            // two columns / rows of integer offsets: each lane picks its 2x2 out of the
            // 3x3 contiguous reads around them (branch-free selects)
            const unsigned char* ra = I + pitch * yy + xx;
            const unsigned char* rb = ra + pitch;
            const unsigned char* rc = rb + pitch;
            const v16 mx = -(ix - ixl), my = -(iy - iyl);  // -1 where a lane is one further
            const v16 a0 = load16(ra), a1 = load16(ra + 1), a2 = load16(ra + 2);
            const v16 b0 = load16(rb), b1 = load16(rb + 1), b2 = load16(rb + 2);
            const v16 c0 = load16(rc), c1 = load16(rc + 1), c2 = load16(rc + 2);
            const v16 p0 = pick(mx, a1, a0), p1 = pick(mx, a2, a1);
            const v16 q0 = pick(mx, b1, b0), q1 = pick(mx, b2, b1);
            const v16 r0 = pick(mx, c1, c0), r1 = pick(mx, c2, c1);
            const v16 i00 = pick(my, q0, p0), i01 = pick(my, q1, p1);
            const v16 i10 = pick(my, r0, q0), i11 = pick(my, r1, q1);
            const v16 h0 = (i00 << 8) + fx * (i01 - i00), h1 = (i10 << 8) + fx * (i11 - i10);
            smp = ((h0 << 8) + fy * (h1 - h0) + 128) >> 8;
        } else {  // one tested lane at a time
            for (int l = 0; l < B; ++l) smp[l] = T[l] ? sample_at(x0 + l, dx[l], dy[l]) : 0;
        }
        __builtin_memcpy(out, &smp, sizeof(smp));
    };

    // a uniform ring: the compass test of the whole row first, branch-free (one SIMD loop
    // over the columns whose compass reads stay in the image); others are flagged for the
    // exact test, which reads every sample on its own there
    unsigned char RF[ROWMAX];
    const int uniform_rows = layout == 0 && W <= ROWMAX;
    if (uniform_rows) {
        int xa = 0, xb = W;
        for (int k = 0; k < 16; k += 4) {
            if (!urow[k]) { xa = W; xb = W; }
            if (-uix[k] > xa) xa = -uix[k];
            if (W - 1 - uix[k] < xb) xb = W - 1 - uix[k];
        }
        if (xb < xa) xb = xa;
        for (int x = 0; x < xa; ++x) RF[x] = 1;
        for (int x = xb; x < W; ++x) RF[x] = 1;
        // conservative, in bytes (32 pixels per AVX2 instruction): a bilinear sample lies
        // between the least and the greatest of its 2x2 source pixels, so a point can only
        // be brighter than c + t where that greatest is, darker than c - t where the least is
        const unsigned char* r0[4];
        for (int j = 0; j < 4; ++j) r0[j] = u0[4 * j] + uix[4 * j];
        // in 32-lane byte vectors (clang vector extensions), then the row's last columns
        typedef unsigned char u8x32 __attribute__((ext_vector_type(32)));
        typedef signed char s8x32 __attribute__((ext_vector_type(32)));
        auto ld32 = [&](const unsigned char* p) -> u8x32 {
            u8x32 v;
            __builtin_memcpy(&v, p, sizeof(v));
            return v;
        };
        const int t8 = tt >> 8 > 255 ? 255 : tt >> 8;
        const u8x32 tv = (u8x32)(0) + (unsigned char)t8;
        const s8x32 nv = (s8x32)(0) + (signed char)need;
        int x = xa;
        for (; x + 32 <= xb; x += 32) {
            const u8x32 c = ld32(crow + x);
            const u8x32 chi = __builtin_elementwise_add_sat(c, tv);
            const u8x32 clo = __builtin_elementwise_sub_sat(c, tv);
            s8x32 nb = (s8x32)(0), nd = (s8x32)(0);
            for (int j = 0; j < 4; ++j) {
                const unsigned char* a = r0[j] + x;
                const u8x32 p = ld32(a), q = ld32(a + 1);
                const u8x32 r = ld32(a + pitch), u = ld32(a + pitch + 1);
                const u8x32 mx = __builtin_elementwise_max(__builtin_elementwise_max(p, q),
                                                           __builtin_elementwise_max(r, u));
                const u8x32 mn = __builtin_elementwise_min(__builtin_elementwise_min(p, q),
                                                           __builtin_elementwise_min(r, u));
                nb -= (s8x32)(mx > chi);  // a comparison gives -1 where it holds
                nd -= (s8x32)(mn < clo);
            }
            const s8x32 f = ((s8x32)(nb >= nv) | (s8x32)(nd >= nv)) & (s8x32)(1);
            __builtin_memcpy(RF + x, &f, sizeof(f));
        }
        for (; x < xb; ++x) {
            const int c = crow[x];
            const int chi = c + t8 > 255 ? 255 : c + t8, clo = c - t8 < 0 ? 0 : c - t8;
            int nb = 0, nd = 0;
            for (int j = 0; j < 4; ++j) {
                const unsigned char* a = r0[j] + x;
                const int p = a[0], q = a[1], r = a[pitch], u = a[pitch + 1];
                const int mx = p > q ? p : q, mx2 = r > u ? r : u;
                const int mn = p < q ? p : q, mn2 = r < u ? r : u;
                nb += (mx > mx2 ? mx : mx2) > chi;
                nd += (mn < mn2 ? mn : mn2) < clo;
            }
            RF[x] = (unsigned char)((nb >= need) | (nd >= need));
        }
    }

    // the next block at or after x0 with a non-zero byte in `flags` (the row pass's flags
    // for a uniform ring, else the table's mask): a tight loop of its own (not inlined), so
    // that skipping a block costs two loads
    struct Scan {
        __attribute__((noinline)) static int next(const unsigned char* flags, int x0, int end) {
            for (; x0 < end; x0 += B) {
                unsigned long long a, b;
                __builtin_memcpy(&a, flags + x0, 8);
                __builtin_memcpy(&b, flags + x0 + 8, 8);
                if (a | b) return x0;
            }
            return end;
        }
    };
    const unsigned char* skip = uniform_rows ? RF : mrow;
    const int blocks_end = W - W % B;
    for (int x0 = Scan::next(skip, 0, blocks_end); x0 < blocks_end;
         x0 = Scan::next(skip, x0 + B, blocks_end)) {
        int any = 0;
        for (int l = 0; l < B; ++l) {
            T[l] = (unsigned char)(mrow[x0 + l] != 0 && (!use_frame_mask || frow[x0 + l] != 0));
            any |= T[l];
        }
        if (!any) continue;
        if (layout != 0) {
            // per-pixel rings: where the block table gives every compass point one integer
            // offset, the same conservative test as a uniform ring's row pass (2x2 maxima
            // and minima in byte vectors); a block it rejects needs no ring arithmetic
            const signed char* bo = (const signed char*)blocks.data
                + (long long)blocks.strides[0] * y + 32 * (x0 / B);
            BO = bo;
            int known = 1;
            for (int j = 0; j < 4; ++j) known &= (bo[8 * j] != -128) & (bo[8 * j + 1] != -128);
            if (known) {
                const u8x16 c = ld16(crow + x0);
                const u8x16 tv = (u8x16)(0) + (unsigned char)(tt >> 8 > 255 ? 255 : tt >> 8);
                const u8x16 chi = __builtin_elementwise_add_sat(c, tv);
                const u8x16 clo = __builtin_elementwise_sub_sat(c, tv);
                s8x16 nb = (s8x16)(0), nd = (s8x16)(0);
                for (int j = 0; j < 4; ++j) {  // the compass points, k = 4 j
                    const int yy = y + bo[8 * j + 1], xx = x0 + bo[8 * j];
                    if (yy < 0 || yy + 1 > H - 1 || xx < 0 || xx + B > W - 1) { known = 0; break; }
                    const unsigned char* a = I + pitch * yy + xx;
                    const u8x16 p = ld16(a), q = ld16(a + 1);
                    const u8x16 r = ld16(a + pitch), u = ld16(a + pitch + 1);
                    const u8x16 mx = __builtin_elementwise_max(__builtin_elementwise_max(p, q),
                                                               __builtin_elementwise_max(r, u));
                    const u8x16 mn = __builtin_elementwise_min(__builtin_elementwise_min(p, q),
                                                               __builtin_elementwise_min(r, u));
                    nb -= (s8x16)(mx > chi);
                    nd -= (s8x16)(mn < clo);
                }
                if (known) {
                    const s8x16 nv = (s8x16)(0) + (signed char)need;
                    s8x16 tm;
                    __builtin_memcpy(&tm, T, sizeof(tm));
                    const s8x16 f = ((s8x16)(nb >= nv) | (s8x16)(nd >= nv)) & tm;
                    if (!__builtin_reduce_or(f)) continue;
                }
            }
        }
        first = 0;
        while (!T[first]) ++first;
        for (int l = 0; l < B; ++l) TM[l] = T[l] ? -1 : 0;
        // the compass points: at least n / 4 of them bright, or dark (every arc of n >= 9
        // covers that many): a necessary condition only
        if (layout == 2) unpack_words(x0);
        COMPASS_SAMPLES
        int flagged = 0;
        for (int l = 0; l < B; ++l) {
            const int c = (int)crow[x0 + l] * 256, hi = c + tt, lo = c - tt;
            const int nb = (S[0][l] > hi) + (S[4][l] > hi) + (S[8][l] > hi) + (S[12][l] > hi);
            const int nd = (S[0][l] < lo) + (S[4][l] < lo) + (S[8][l] < lo) + (S[12][l] < lo);
            F[l] = (unsigned char)(T[l] & ((nb >= need) | (nd >= need)));
            flagged += F[l];
        }
        if (flagged == 0) continue;
        OTHER_SAMPLES
        // the bright / dark masks and the run test of every lane (SIMD loops); the score
        // of the lanes that are corners
        int BM[B], DM[B], HI[B], LO[B];
        for (int l = 0; l < B; ++l) {
            const int c = (int)crow[x0 + l] * 256;
            HI[l] = c + tt; LO[l] = c - tt; BM[l] = 0; DM[l] = 0;
        }
        for (int k = 0; k < 16; ++k)
            for (int l = 0; l < B; ++l) {
                BM[l] |= (S[k][l] > HI[l]) << k;
                DM[l] |= (S[k][l] < LO[l]) << k;
            }
        int RUN[B];
        for (int l = 0; l < B; ++l) {
            int rb = BM[l] | ((BM[l] & 0x7FFF) << 16), rd = DM[l] | ((DM[l] & 0x7FFF) << 16);
            rb &= rb >> 1; rb &= rb >> 2; rb &= rb >> 4; rb &= rb >> (n - 8);
            rd &= rd >> 1; rd &= rd >> 2; rd &= rd >> 4; rd &= rd >> (n - 8);
            RUN[l] = F[l] & (((rb | rd) & 0xFFFF) != 0);
        }
        for (int l = 0; l < B; ++l) {
            if (!RUN[l]) continue;
            const int c = (int)crow[x0 + l] * 256;
            int d[16];
            for (int k = 0; k < 16; ++k) d[k] = S[k][l] - c;
            int arc = 0;
            const int sc = score_of(d, BM[l], DM[l], arc);
            write(x0 + l, sc, arc);
        }
    }
    for (int x = blocks_end; x < W; ++x)  // the row's last columns: one pixel at a time
        if (mrow[x] != 0 && (!use_frame_mask || frow[x] != 0)) test_pixel(x);
"""


def block_offsets(packed: np.ndarray, mask: np.ndarray, layout: str) -> np.ndarray:
    """``[H, W // BLOCK, 32]`` int8: per block of :data:`BLOCK` pixels of a row, the integer
    offset ``(dx, dy)`` of each of the 16 ring points shared by all its tested pixels
    (``mask`` non-zero), or ``-128`` where they differ, none is tested, or it is out of
    int8 range (2 B/px). The native kernel's conservative pre-test of per-pixel rings reads
    the compass points' (a block it rejects costs no ring arithmetic at all), and its
    samples of a point with a shared offset read contiguous bytes without comparing the
    lanes' offsets. ``packed``: the table's words (``[H*W, 3]`` affine, ``[H*W, 16]``
    exact)."""
    from ..ring.fixed_point import affine_offsets, unpack_offsets

    h, w = mask.shape
    nb = w // BLOCK
    out = np.full((h, nb, 32), -128, np.int8)
    if nb == 0:
        return out
    offsets = affine_offsets if layout == "affine" else unpack_offsets
    table = packed.reshape(h, w, -1)[:, : nb * BLOCK]
    for y0 in range(0, h, 16):  # in row chunks: a few MB at a time
        y1 = min(h, y0 + 16)
        q = offsets(table[y0:y1].reshape(-1, table.shape[-1])) >> 8  # [P, 16, 2]
        q = q.reshape(y1 - y0, nb, BLOCK, 32)  # (dx, dy) of point k at 2 k, 2 k + 1
        m = mask[y0:y1, : nb * BLOCK].reshape(y1 - y0, nb, BLOCK, 1) != 0
        lo = np.where(m, q, 1 << 20).min(axis=2)
        hi = np.where(m, q, -(1 << 20)).max(axis=2)
        ok = (lo == hi) & (lo > -128) & (lo < 128)
        out[y0:y1] = np.where(ok, lo, -128).astype(np.int8)
    return out


def _snippet(layout: str) -> str:
    from ..ring import RING_COS_Q14, RING_SIN_Q14

    cos, sin = [int(v) for v in RING_COS_Q14], [int(v) for v in RING_SIN_Q14]
    # one local type per ring point carrying its Q14 cosine and sine as literals, so each
    # point's SIMD loop is compiled with its own constants
    types = " ".join(
        f"struct P{k} {{ enum {{ k = {k}, c = {cos[k]}, s = {sin[k]} }}; }};" for k in range(16)
    )
    compass = " ".join(f"samples(x0, P{k}{{}});" for k in range(0, 16, 4))

    def rot(v: str, r: int) -> str:
        return (
            f"__builtin_shufflevector({v}, {v}, {', '.join(str((r + i) % 16) for i in range(16))})"
        )

    cases = " ".join(
        f"case {e}: l2 = __builtin_elementwise_min(lo, {rot('lo', e)}); "
        f"h2 = __builtin_elementwise_max(hi, {rot('hi', e)}); break;"
        for e in range(1, 9)
    )
    others = " ".join(f"samples(x0, P{k}{{}});" for k in range(16) if k % 4)
    return (
        _SNIPPET.replace("RING_COS", ", ".join(map(str, cos)))
        .replace("RING_SIN", ", ".join(map(str, sin)))
        .replace("LAYOUT_CODE", str(_LAYOUT_CODE[layout]))
        .replace("POINT_TYPES", types)
        .replace("ROT1(d)", rot("d", 1))
        .replace("ROT2(lo)", rot("lo", 2))
        .replace("ROT2(hi)", rot("hi", 2))
        .replace("ROT4(lo)", rot("lo", 4))
        .replace("ROT4(hi)", rot("hi", 4))
        .replace("ROT_CASES", cases)
        .replace("COMPASS_SAMPLES", compass)
        .replace("OTHER_SAMPLES", others)
        .replace("BLOCK", str(BLOCK))
        .replace("ROWMAX", str(ROWMAX))
    )


@functools.cache
def _row_function(layout: str) -> wp.Function:
    @wp.func_native(_snippet(layout))
    def fast_row(
        img: wp.array2d(dtype=wp.uint8),
        mask: wp.array2d(dtype=wp.uint8),
        frame_mask: wp.array2d(dtype=wp.uint8),
        lut: wp.array2d(dtype=wp.int32),
        blocks: wp.array2d(dtype=wp.int8),
        y: int,
        tt: int,
        n: int,
        use_frame_mask: int,
        keep: int,
        scores: wp.array2d(dtype=wp.int32),
        corners: wp.array(dtype=wp.vec2i),
        count: wp.array(dtype=wp.int32),
    ) -> None: ...

    return fast_row


@functools.cache
def row_score_kernel(layout: str) -> wp.Kernel:
    """The native segment test of ring ``layout`` (one of :data:`NATIVE_LAYOUTS`) on the
    rows ``row0 ..`` of a band (thread ``i``: image row ``row0 + i``), CPU only.

    Arguments: ``img``, the table's ``mask``, the per-frame ``frame_mask`` (read only when
    the frame params say so), the ring table's words ``lut``, the frame ``params``,
    ``row0``, the rows ``keep0 .. keep1 - 1`` whose corners are listed, then the outputs
    ``scores`` (corners only), ``corners`` and ``count`` (one counter).
    """
    fast_row = _row_function(layout)

    @wp.kernel(enable_backward=False, module="unique")
    def fast_score_rows(
        img: wp.array2d(dtype=wp.uint8),
        mask: wp.array2d(dtype=wp.uint8),
        frame_mask: wp.array2d(dtype=wp.uint8),
        lut: wp.array2d(dtype=wp.int32),
        blocks: wp.array2d(dtype=wp.int8),
        params: wp.array(dtype=FrameParams),
        row0: int,
        keep0: int,
        keep1: int,
        scores: wp.array2d(dtype=wp.int32),
        corners: wp.array(dtype=wp.vec2i),
        count: wp.array(dtype=wp.int32),
    ):
        y = row0 + wp.tid()
        fp = params[0]
        keep = wp.where(y >= keep0 and y < keep1, 1, 0)
        fast_row(
            img,
            mask,
            frame_mask,
            lut,
            blocks,
            y,
            fp.threshold * 256,
            fp.n,
            fp.use_frame_mask,
            keep,
            scores,
            corners,
            count,
        )

    return fast_score_rows
