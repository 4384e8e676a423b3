/* Fused ray-to-point attention (eq. 1-2), cues and context retrieval (§3.3) for a range of rays.
 *
 * The reference is pointweave/model/attention.py (RayPointAttention) and retrieval.py
 * (retrieve_context); this computes the same values in one pass per block of rays, keeping the
 * (pairs x features) intermediates in a few KB of stack instead of ~100 MB of tensors.
 *
 * gamma(x) = [x, sin(w_k x), cos(w_k x)] with w_k = w_0 2^k: in float32, fl(x w_k) = fl(x w_0) 2^k
 * exactly, so sin/cos of every frequency follow from those of fl(x w_0) by the double-angle
 * recurrence, carried in double (error ~2^k 1e-16) and rounded to float once.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>
#ifdef __FMA__
#include <immintrin.h>
#endif

#define BLOCK 16 /* rays per block */
#define KMAX 64
#define PMAX (BLOCK * KMAX)

static const double TWO_OVER_PI = 6.36619772367581382433e-01;
static const double PIO2_1 = 1.57079632673412561417e+00;
static const double PIO2_2 = 6.07710050630396597660e-11;
static const double PIO2_3 = 2.02226624871116645580e-21;
static const double MAGIC = 6755399441055744.0; /* 1.5 * 2^52 */

typedef float v8f __attribute__((vector_size(32)));
typedef float v4f __attribute__((vector_size(16)));

/* acc + w v for 8 lanes. The file is built without contraction (the retrieval's projection must round as
   the reference's does), so the sums of eq. 2 and of z_i ask for fused multiply-adds by name: they halve the
   kernel's arithmetic, and the reference's own matmuls (MKL) use FMA in another order anyway */
static inline v8f fma8(float w, v8f v, v8f acc) {
#ifdef __FMA__
    return (v8f)_mm256_fmadd_ps(_mm256_set1_ps(w), (__m256)v, (__m256)acc);
#else
    return acc + w * v;
#endif
}

/* The sines and cosines are carried in double. With AVX-512 a group of 8 lanes is one register; with
   AVX2 (or less) it is two halves of 4, written out, because a 64-byte vector there goes through the
   stack and every conversion back to float waits on a store. The arithmetic per lane is the same. */
#ifdef __AVX512F__
#define DW 8
typedef double vd __attribute__((vector_size(64)));
typedef int64_t vl __attribute__((vector_size(64)));
#else
#define DW 4
typedef double vd __attribute__((vector_size(32)));
typedef int64_t vl __attribute__((vector_size(32)));
#endif
#define NH (8 / DW) /* double vectors per 8 lanes */

/* sin and cos of DW lanes in double: Cody-Waite reduction by pi/2, fdlibm's kernel polynomials,
   libm for lanes beyond 1e5 (where the 3-part reduction loses bits) and for non-finite ones */
static inline void sincos_d(vd x, vd *s_out, vd *c_out) {
    const vd shifted = x * TWO_OVER_PI + MAGIC;
    const vd qf = shifted - MAGIC;
    /* the quadrant's low bits are the low mantissa bits of x 2/pi + 1.5 2^52 (two's complement, exact for
       |x| <= 1e5, the lanes kept): no double -> int64 conversion, which AVX2 has no instruction for */
    const vl q = (vl)shifted;
    vd r = x - qf * PIO2_1;
    r = r - qf * PIO2_2;
    r = r - qf * PIO2_3;
    const vd z = r * r;
    const vd sp = r + r * z * (-1.66666666666666324348e-01 + z * (8.33333333332248946124e-03 +
                  z * (-1.98412698298579493134e-04 + z * (2.75573137070700676789e-06 +
                  z * (-2.50507602534068634195e-08 + z * 1.58969099521155010221e-10)))));
    const vd cp = 1.0 - 0.5 * z + z * z * (4.16666666666666019037e-02 + z * (-1.38888888888741095749e-03 +
                  z * (2.48015872894767294178e-05 + z * (-2.75573143513906633035e-07 +
                  z * (2.08757232129817482790e-09 + z * -1.13596475577881948265e-11)))));
    const vl odd = -(q & 1); /* all ones where the quadrant is odd: sin and cos swap */
    const vl spl = (vl)sp, cpl = (vl)cp;
    vl ss = (cpl & odd) | (spl & ~odd), cc = (spl & odd) | (cpl & ~odd);
    ss ^= (q & 2) << 62;        /* quadrants 2, 3: -sin */
    cc ^= ((q + 1) & 2) << 62;  /* quadrants 1, 2: -cos */
    vd s = (vd)ss, c = (vd)cc;
    const vl ok = (x <= 1e5) & (x >= -1e5); /* false for NaN too */
    int64_t all = -1;
    for (int i = 0; i < DW; ++i) all &= ok[i];
    if (!all)
        for (int i = 0; i < DW; ++i)
            if (!ok[i]) { s[i] = sin(x[i]); c[i] = cos(x[i]); }
    *s_out = s; *c_out = c;
}

/* 8 float lanes <-> NH double vectors */
static inline void widen(v8f v, vd out[NH]) {
#if DW == 8
    out[0] = __builtin_convertvector(v, vd);
#else
    out[0] = __builtin_convertvector(__builtin_shufflevector(v, v, 0, 1, 2, 3), vd);
    out[1] = __builtin_convertvector(__builtin_shufflevector(v, v, 4, 5, 6, 7), vd);
#endif
}
static inline v8f narrow(const vd in[NH]) {
#if DW == 8
    return __builtin_convertvector(in[0], v8f);
#else
    const v4f lo = __builtin_convertvector(in[0], v4f), hi = __builtin_convertvector(in[1], v4f);
    return __builtin_shufflevector(lo, hi, 0, 1, 2, 3, 4, 5, 6, 7);
#endif
}

/* acc[o] += W[o][col_id] v + sum_k W[o][col_s + k] sin(w0 2^k v) + W[o][col_c + k] cos(w0 2^k v), o < NOUT, for
   8 lanes v; W rows have stride ldw */
#define ENCODE(NOUT, v, w0, L, W, ldw, col_id, col_s, col_c, acc)                                     \
    do {                                                                                               \
        const v8f v_ = (v);                                                                            \
        for (int o_ = 0; o_ < (NOUT); ++o_) (acc)[o_] = fma8((W)[o_ * (ldw) + (col_id)], v_, (acc)[o_]); \
        vd x_[NH], s_[NH], c_[NH];                                                                     \
        widen(v_ * (w0), x_);                                                                          \
        for (int h_ = 0; h_ < NH; ++h_) sincos_d(x_[h_], &s_[h_], &c_[h_]);                            \
        for (int k_ = 0; k_ < (L); ++k_) {                                                             \
            if (k_ > 0) {                                                                              \
                for (int h_ = 0; h_ < NH; ++h_) {                                                      \
                    const vd s2_ = 2.0 * s_[h_] * c_[h_];                                              \
                    c_[h_] = (c_[h_] - s_[h_]) * (c_[h_] + s_[h_]);                                    \
                    s_[h_] = s2_;                                                                      \
                }                                                                                      \
            }                                                                                          \
            const v8f fs_ = narrow(s_), fc_ = narrow(c_);                                              \
            for (int o_ = 0; o_ < (NOUT); ++o_)                                                        \
                (acc)[o_] = fma8((W)[o_ * (ldw) + (col_c) + k_], fc_,                                  \
                                 fma8((W)[o_ * (ldw) + (col_s) + k_], fs_, (acc)[o_]));                \
        }                                                                                              \
    } while (0)

static inline v8f load8(const float *p) { v8f v; memcpy(&v, p, sizeof v); return v; }
static inline void store8(float *p, v8f v) { memcpy(p, &v, sizeof v); }

static inline float bilinear(const float *img, int H, int W, float ix, float iy) {
    /* grid_sample(align_corners=False, padding_mode="border") at unnormalized, clipped (ix, iy) */
    const float x0f = floorf(ix), y0f = floorf(iy);
    const int x0 = (int)x0f, y0 = (int)y0f, x1 = x0 + 1, y1 = y0 + 1;
    const float wx1 = ix - x0f, wx0 = (x0f + 1.0f) - ix, wy1 = iy - y0f, wy0 = (y0f + 1.0f) - iy;
    const float nw = wx0 * wy0, ne = wx1 * wy0, sw = wx0 * wy1, se = wx1 * wy1;
    float out = 0.0f;
    if (x0 >= 0 && x0 < W && y0 >= 0 && y0 < H) out += img[(int64_t)y0 * W + x0] * nw;
    if (x1 >= 0 && x1 < W && y0 >= 0 && y0 < H) out += img[(int64_t)y0 * W + x1] * ne;
    if (x0 >= 0 && x0 < W && y1 >= 0 && y1 < H) out += img[(int64_t)y1 * W + x0] * sw;
    if (x1 >= 0 && x1 < W && y1 >= 0 && y1 < H) out += img[(int64_t)y1 * W + x1] * se;
    return out;
}

static inline float unnormalize_clip(float g, int size) {
    float v = ((g + 1.0f) * size - 1.0f) / 2.0f;
    return fminf((float)(size - 1), fmaxf(v, 0.0f));
}

/* Geometry of one pass. ints: [B, n_per_b, K, C, R, M, Mt, L_len, L_off, L_dir, Vc, Hc, Wc, retrieval]
 * floats: [w0_len, w0_off, w0_dir, f_bias, bg_score, weight_eps, clip, depth_eps_retrieval, ramp_px]
 * (ramp_px: the validity ramp's width in pixels, 0 for the hard mask) */
void fused_attend(int64_t r0, int64_t r1, const int64_t *ints, const float *fl,
                  const float *o, const float *d, const float *ex, const float *ey,
                  const int64_t *idx, const uint8_t *valid, const float *pos, const float *nrm,
                  const float *table, const float *wf, const float *Wu, const float *bu, const float *bg_value,
                  const float *images, const float *logdepth, const float *camK, const float *camW, const int64_t *views,
                  float *z_out, float *cues_out, float *alpha_out, float *alpha_bg_out, int64_t *count_out,
                  float *w_out) {
    const int64_t n_per_b = ints[1], M = ints[5];
    const int K = (int)ints[2]; /* C = 32 and R = 8: checked by the caller */
    const int Ll = (int)ints[7], Lo = (int)ints[8], Ld = (int)ints[9], Vc = (int)ints[10];
    const int Hc = (int)ints[11], Wc = (int)ints[12], do_retrieval = (int)ints[13];
    const int64_t Vtot = ints[14];
    const float w0l = fl[0], w0o = fl[1], w0d = fl[2], fbias = fl[3], s_bg = fl[4], weps = fl[5], clip = fl[6];
    const float reps = fl[7], ramp_px = fl[8];
    const int dim_g = 3 * (1 + 2 * Ll), dim_d = 3 * (1 + 2 * Ld), dim_o = 3 * (1 + 2 * Lo);
    const int ldu = dim_d + dim_o + 1 + 2 * Ld; /* u_theta weight row length */

    for (int64_t b0 = r0; b0 < r1; b0 += BLOCK) {
        const int nb = (int)((r1 - b0) < BLOCK ? (r1 - b0) : BLOCK);
        const int P = nb * K;
        float x[PMAX + 8], y[PMAX + 8], t[PMAX + 8], tt[PMAX + 8], off[3][PMAX + 8], cs[PMAX + 8];
        float sacc[PMAX + 8], uacc[8 * PMAX + 8];
        uint8_t val[PMAX];
        int64_t gi[PMAX];
        /* eq. 1: the pair geometry, in the reference's order of float operations */
        for (int i = 0; i < nb; ++i) {
            const int64_t ray = b0 + i, b = ray / n_per_b;
            const float *oi = o + 3 * ray, *di = d + 3 * ray, *exi = ex + 3 * ray, *eyi = ey + 3 * ray;
            float t0 = 3.4028234663852886e38f;
            int any = 0;
            for (int j = 0; j < K; ++j) {
                const int p = i * K + j;
                const int64_t g = b * M + idx[ray * K + j];
                gi[p] = g;
                val[p] = valid[ray * K + j];
                const float *pj = pos + 3 * g, *nj = nrm + 3 * g;
                const float r0_ = pj[0] - oi[0], r1_ = pj[1] - oi[1], r2_ = pj[2] - oi[2];
                x[p] = r0_ * exi[0] + r1_ * exi[1] + r2_ * exi[2];
                y[p] = r0_ * eyi[0] + r1_ * eyi[1] + r2_ * eyi[2];
                t[p] = r0_ * di[0] + r1_ * di[1] + r2_ * di[2];
                cs[p] = nj[0] * di[0] + nj[1] * di[1] + nj[2] * di[2];
                for (int cc = 0; cc < 3; ++cc) off[cc][p] = x[p] * exi[cc] + y[p] * eyi[cc];
                if (val[p]) { any = 1; if (t[p] < t0) t0 = t[p]; }
            }
            if (!any) t0 = 0.0f;
            for (int j = 0; j < K; ++j) tt[i * K + j] = t[i * K + j] - t0;
        }
        /* eq. 2, 8 pairs at a time with every accumulator in registers: s = f(gamma(g)) and
           u = W_o gamma(offset) + W_c gamma(cos) + (W_d gamma(d_i) + bias, the per-ray part) */
        for (int p = P; p < ((P + 7) & ~7); ++p) {  /* pad the last lanes (their results are unused) */
            x[p] = y[p] = tt[p] = cs[p] = off[0][p] = off[1][p] = off[2][p] = 0.0f;
        }
        for (int p0 = 0; p0 < P; p0 += 8) {
            v8f as[1] = {{0}};
            v8f au[8];
            for (int r = 0; r < 8; ++r) au[r] = (v8f){0};
            ENCODE(1, load8(x + p0), w0l, Ll, wf, dim_g, 0, 3, 3 + 3 * Ll, as);
            ENCODE(1, load8(y + p0), w0l, Ll, wf, dim_g, 1, 3 + Ll, 3 + 4 * Ll, as);
            ENCODE(1, load8(tt + p0), w0l, Ll, wf, dim_g, 2, 3 + 2 * Ll, 3 + 5 * Ll, as);
            for (int cc = 0; cc < 3; ++cc)
                ENCODE(8, load8(off[cc] + p0), w0o, Lo, Wu, ldu, dim_d + cc, dim_d + 3 + cc * Lo,
                       dim_d + 3 + 3 * Lo + cc * Lo, au);
            ENCODE(8, load8(cs + p0), w0d, Ld, Wu, ldu, dim_d + dim_o, dim_d + dim_o + 1, dim_d + dim_o + 1 + Ld, au);
            store8(sacc + p0, as[0]);
            for (int r = 0; r < 8; ++r) store8(uacc + r * PMAX + p0, au[r]);
        }
        {   /* the per-ray part W_d gamma(d_i) + bias, 8 rays at a time */
            for (int i0 = 0; i0 < nb; i0 += 8) {
                float dv[3][8] = {{0}};
                for (int i = i0; i < nb && i < i0 + 8; ++i)
                    for (int cc = 0; cc < 3; ++cc) dv[cc][i - i0] = d[3 * (b0 + i) + cc];
                v8f au[8];
                for (int r = 0; r < 8; ++r) au[r] = (v8f){0};
                for (int cc = 0; cc < 3; ++cc)
                    ENCODE(8, load8(dv[cc]), w0d, Ld, Wu, ldu, cc, 3 + cc * Ld, 3 + 3 * Ld + cc * Ld, au);
                for (int r = 0; r < 8; ++r)
                    for (int i = i0; i < nb && i < i0 + 8; ++i) {
                        const float up = au[r][i - i0] + bu[r];
                        for (int j = 0; j < K; ++j) uacc[r * PMAX + i * K + j] += up;
                    }
            }
        }
        /* softmax over the candidates and the background, z_i, the cues, and the retrieval */
        for (int i = 0; i < nb; ++i) {
            const int64_t ray = b0 + i, b = ray / n_per_b;
            float logit[KMAX + 1], logp[KMAX + 1], prob[KMAX + 1];
            float m = s_bg;
            for (int j = 0; j < K; ++j) {
                const int p = i * K + j;
                logit[j] = val[p] ? sacc[p] + fbias : -INFINITY;
                if (logit[j] > m) m = logit[j];
            }
            logit[K] = s_bg;
            float sum = 0.0f;
            for (int j = 0; j <= K; ++j) { prob[j] = expf(logit[j] - m); sum += prob[j]; }
            const float ls = logf(sum), inv = 1.0f / sum;
            for (int j = 0; j <= K; ++j) { logp[j] = (logit[j] - m) - ls; prob[j] *= inv; }
            float mass = 0.0f, num = 0.0f, ent = 0.0f, m1 = -INFINITY, m2 = -INFINITY;
            int top = 0, cnt = 0;
            float best = -INFINITY;
            for (int j = 0; j < K; ++j) {
                const int p = i * K + j;
                const float a = prob[j];
                mass += a;
                num += a * t[p];
                if (val[p]) { ent += a * logp[j]; ++cnt; }
                if (a > m1) { m2 = m1; m1 = a; } else if (a > m2) { m2 = a; }
                if (a > best) { best = a; top = j; }
                alpha_out[ray * K + j] = a;
            }
            ent += prob[K] * logp[K];
            const float gap = K >= 2 ? m1 - m2 : prob[0];
            const int pt = i * K + top;
            float rr = x[pt] * x[pt] + y[pt] * y[pt];
            rr = rr < 1e-20f ? 1e-20f : rr;
            const float perp = cnt ? sqrtf(rr) : 0.0f;
            const float depth = num / (mass + weps);
            float *cue = cues_out + 5 * ray;
            cue[0] = depth; cue[1] = mass; cue[2] = -ent; cue[3] = gap; cue[4] = perp;
            alpha_bg_out[ray] = prob[K];
            count_out[ray] = cnt;
            /* z_i = sum_j sum_r w_jr T[r, j] + alpha_bg v_bg, w_j0 = alpha_j, w_jr = alpha_j u_jr (C = 32: 4 registers) */
            v8f zi[4] = {{0}, {0}, {0}, {0}};
            for (int j = 0; j < K; ++j) {
                const int p = i * K + j;
                if (!val[p]) continue;
                const float a = prob[j];
                const float *T0 = table + gi[p] * (int64_t)(8 + 1) * 32; /* point-major: [b_j; A_j^T] contiguous */
                for (int c = 0; c < 4; ++c) zi[c] = fma8(a, load8(T0 + 8 * c), zi[c]);
                for (int r = 0; r < 8; ++r) {
                    const float w = a * uacc[r * PMAX + p];
                    const float *Tr = T0 + (r + 1) * 32;
                    for (int c = 0; c < 4; ++c) zi[c] = fma8(w, load8(Tr + 8 * c), zi[c]);
                }
            }
            float *zo = z_out + ray * 32;
            for (int c = 0; c < 4; ++c) store8(zo + 8 * c, zi[c] + prob[K] * load8(bg_value + 8 * c));
            if (!do_retrieval) continue;
            /* §3.3 retrieval at x_i = o_i + d̂_i d_i */
            const float *oi = o + 3 * ray, *di = d + 3 * ray;
            const float xw[3] = {oi[0] + depth * di[0], oi[1] + depth * di[1], oi[2] + depth * di[2]};
            float *wo = w_out + ray * 5 * Vc;
            for (int vi = 0; vi < Vc; ++vi) {
                const int64_t v = views[vi], bv = b * Vtot + v;
                const float *Kc = camK + 9 * bv, *Rt = camW + 16 * bv;
                float cam[3];
                for (int k = 0; k < 3; ++k)
                    cam[k] = (xw[0] * Rt[4 * k] + xw[1] * Rt[4 * k + 1] + xw[2] * Rt[4 * k + 2]) + Rt[4 * k + 3];
                const float zc = cam[2];
                const int front = zc > reps;
                const float zs = front ? zc : 1.0f;
                const float u = (Kc[0] * cam[0] + Kc[1] * cam[1]) / zs + Kc[2];
                const float vv = Kc[4] * cam[1] / zs + Kc[5];
                const int inside = front && u >= 0 && u <= Wc && vv >= 0 && vv <= Hc && isfinite(u) && isfinite(vv);
                const float gx = inside ? 2 * u / Wc - 1 : 0.0f, gy = inside ? 2 * vv / Hc - 1 : 0.0f;
                const float ix = unnormalize_clip(gx, Wc), iy = unnormalize_clip(gy, Hc);
                const int64_t plane = (int64_t)Hc * Wc;
                const float *img = images + bv * 3 * plane;
                float *wv = wo + 5 * vi;
                if (inside) {
                    float m = 1.0f;
                    if (ramp_px > 0) {
                        const float edge = fminf(fminf(u, (float)Wc - u), fminf(vv, (float)Hc - vv));
                        m = fminf(fmaxf(edge / ramp_px, 0.0f), 1.0f);
                    }
                    for (int ch = 0; ch < 3; ++ch) wv[ch] = bilinear(img + ch * plane, Hc, Wc, ix, iy) * m;
                    const float ld = bilinear(logdepth + bv * plane, Hc, Wc, ix, iy);
                    float occ = logf(zs < reps ? reps : zs) - ld;
                    occ = occ < -clip ? -clip : (occ > clip ? clip : occ);
                    wv[3] = m; wv[4] = occ * m;
                } else {
                    for (int ch = 0; ch < 5; ++ch) wv[ch] = 0.0f;
                }
            }
        }
    }
}
