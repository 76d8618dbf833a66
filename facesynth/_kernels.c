/* facesynth's optional C kernels (see facesynth.functional and facesynth.camera).
 *
 * Fused project-and-sample kernel of the render (paper Eq. 1-2), for x86-64 with AVX2 + FMA
 * and an AVX-512 variant chosen at run time. For each 3D point of a table: project it with the
 * 3x4 camera matrix M, sample the photo there with cubic convolution (Keys, a = -0.75, as
 * OpenCV's INTER_CUBIC) and round to uint8, in one pass. The points come planar (all x, all y,
 * all z: plain vector loads); the projection and the cubic weights run 8 points at a time; each
 * sample reads its 4x4 footprint as 4 rows of 16 bytes from a BGRA uint8 image. This is ~2x
 * faster than cv2.transform + convertPointsFromHomogeneous + cv2.remap(INTER_CUBIC) + rounding,
 * whose cubic path is scalar. Results match OpenCV to within one grey level (OpenCV quantizes
 * the sample position to 1/32 px, this kernel does not).
 *
 * Samples whose footprint lies inside `base` (the photo) read it; the others read `padded` (the
 * photo with its out-of-image fill, `pad` px each side), with the same 16-byte row loads while
 * the footprint lies inside it and each tap clamped beyond it (border replicate). Without
 * `padded`, the kernel stops at the first point that needs it and returns its index, so the
 * caller builds the padded copy only when a view needs it and resumes there.
 *
 * Also: Levenberg-Marquardt pose refinement, the soft-symmetry passes and the input preparation
 * (black-border mask, smooth pad), in plain C for any CPU.
 * Built as the optional extension facesynth._kernels (setup.py); facesynth falls back to
 * numpy/OpenCV when it is missing, and for the sampler when the CPU lacks AVX2/FMA (AVAILABLE 0).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#define FS_X86 1
#include <immintrin.h>
#else
#define FS_X86 0
#endif

#if FS_X86
/* The kernel body, shared by the ISA variants below. They differ only in how a footprint's four
 * 16-byte rows (4 taps x BGRA) are weighted and summed: ZERO declares the accumulator, ROW(px, w)
 * adds row px (an __m128i) times its vertical weight w, SUM(r4, k) weights the four taps of
 * point k horizontally and leaves the BGRA sums in the __m128 r4. */
#define FS_DEFINE_CUBIC(NAME, TARGET, ZERO, ROW, SUM)                                                   \
__attribute__((target(TARGET)))                                                                          \
static Py_ssize_t NAME(const float *U, Py_ssize_t n, const double *Md, const uint8_t *base, int H, int W, \
                       const uint8_t *padded, int Hp, int Wp, int pad, Py_ssize_t start, uint8_t *out)    \
{                                                                                                        \
    const __m256 one = _mm256_set1_ps(1.0f);                                                             \
    const float a = -0.75f;                                                                              \
    const __m256 A = _mm256_set1_ps(a), c5A = _mm256_set1_ps(-5.0f * a), c8A = _mm256_set1_ps(8.0f * a), \
                 c4A = _mm256_set1_ps(-4.0f * a), A2 = _mm256_set1_ps(a + 2.0f), A3 = _mm256_set1_ps(a + 3.0f); \
    const __m256 lim = _mm256_set1_ps(1e6f), nlim = _mm256_set1_ps(-1e6f);                               \
    /* the floor(u), floor(v) whose 4x4 footprint lies inside the photo, and the padded copy */      \
    const __m256 blo = _mm256_set1_ps(1.0f), bhx = _mm256_set1_ps((float)(W - 3)), bhy = _mm256_set1_ps((float)(H - 3)); \
    const __m256 plo = _mm256_set1_ps(1.0f - pad), phx = _mm256_set1_ps((float)(Wp - 3 - pad)),          \
                 phy = _mm256_set1_ps((float)(Hp - 3 - pad));                                            \
    __m256 m[12];                                                                                        \
    for (int i = 0; i < 12; i++)                                                                         \
        m[i] = _mm256_set1_ps((float)Md[i]);                                                             \
    const Py_ssize_t stride = (Py_ssize_t)W * 4, pstride = (Py_ssize_t)Wp * 4;                           \
    float WX[4][8], WY[4][8];                                                                            \
    int IX[8], IY[8];                                                                                    \
    for (Py_ssize_t i0 = start; i0 < n; i0 += 8) {                                                       \
        int cnt = n - i0 < 8 ? (int)(n - i0) : 8;                                                        \
        __m256 X, Y, Z;                                                                                  \
        if (cnt == 8) {                                                                                  \
            X = _mm256_loadu_ps(U + i0);                                                                 \
            Y = _mm256_loadu_ps(U + n + i0);                                                             \
            Z = _mm256_loadu_ps(U + 2 * n + i0);                                                         \
        } else {                                                                                         \
            float x[8] = {0}, y[8] = {0}, z[8] = {1, 1, 1, 1, 1, 1, 1, 1};                               \
            for (int k = 0; k < cnt; k++) {                                                              \
                x[k] = U[i0 + k];                                                                        \
                y[k] = U[n + i0 + k];                                                                    \
                z[k] = U[2 * n + i0 + k];                                                                \
            }                                                                                            \
            X = _mm256_loadu_ps(x);                                                                      \
            Y = _mm256_loadu_ps(y);                                                                      \
            Z = _mm256_loadu_ps(z);                                                                      \
        }                                                                                                \
        __m256 qz = _mm256_fmadd_ps(m[8], X, _mm256_fmadd_ps(m[9], Y, _mm256_fmadd_ps(m[10], Z, m[11]))); \
        __m256 iz = _mm256_div_ps(one, qz);                                                              \
        __m256 u = _mm256_mul_ps(_mm256_fmadd_ps(m[0], X, _mm256_fmadd_ps(m[1], Y, _mm256_fmadd_ps(m[2], Z, m[3]))), iz); \
        __m256 v = _mm256_mul_ps(_mm256_fmadd_ps(m[4], X, _mm256_fmadd_ps(m[5], Y, _mm256_fmadd_ps(m[6], Z, m[7]))), iz); \
        /* far (or non-finite) positions stay in int range: max/min return the bound for NaN */     \
        u = _mm256_min_ps(_mm256_max_ps(u, nlim), lim);                                                  \
        v = _mm256_min_ps(_mm256_max_ps(v, nlim), lim);                                                  \
        __m256 fu = _mm256_floor_ps(u), fv = _mm256_floor_ps(v);                                         \
        __m256 t[2] = {_mm256_sub_ps(u, fu), _mm256_sub_ps(v, fv)};                                      \
        _mm256_storeu_si256((__m256i *)IX, _mm256_cvttps_epi32(fu));                                     \
        _mm256_storeu_si256((__m256i *)IY, _mm256_cvttps_epi32(fv));                                     \
        for (int d = 0; d < 2; d++) {                                                                    \
            __m256 tt = t[d], t1 = _mm256_add_ps(tt, one), s = _mm256_sub_ps(one, tt);                   \
            __m256 w0 = _mm256_fmadd_ps(_mm256_fmadd_ps(_mm256_fmadd_ps(A, t1, c5A), t1, c8A), t1, c4A); \
            __m256 w1 = _mm256_fmadd_ps(_mm256_fmsub_ps(A2, tt, A3), _mm256_mul_ps(tt, tt), one);        \
            __m256 w2 = _mm256_fmadd_ps(_mm256_fmsub_ps(A2, s, A3), _mm256_mul_ps(s, s), one);           \
            __m256 w3 = _mm256_sub_ps(_mm256_sub_ps(_mm256_sub_ps(one, w0), w1), w2);                    \
            float(*Wd)[8] = d == 0 ? WX : WY;                                                            \
            _mm256_storeu_ps(Wd[0], w0);                                                                 \
            _mm256_storeu_ps(Wd[1], w1);                                                                 \
            _mm256_storeu_ps(Wd[2], w2);                                                                 \
            _mm256_storeu_ps(Wd[3], w3);                                                                 \
        }                                                                                                \
        /* all 8 footprints inside the photo (most groups), or all inside the padded copy (whose   \
         * interior is the photo: the same samples): no per-point bounds checks */                  \
        const uint8_t *gimg = NULL;                                                                      \
        Py_ssize_t gstep = stride;                                                                       \
        int gpad = 0;                                                                                    \
        if (cnt == 8) {                                                                                  \
            if (_mm256_movemask_ps(_mm256_and_ps(_mm256_and_ps(_mm256_cmp_ps(fu, blo, _CMP_GE_OQ),          \
                                                               _mm256_cmp_ps(fu, bhx, _CMP_LE_OQ)),         \
                                                 _mm256_and_ps(_mm256_cmp_ps(fv, blo, _CMP_GE_OQ),          \
                                                               _mm256_cmp_ps(fv, bhy, _CMP_LE_OQ)))) == 0xFF) { \
                gimg = base;                                                                             \
            } else if (padded != NULL &&                                                                 \
                       _mm256_movemask_ps(_mm256_and_ps(_mm256_and_ps(_mm256_cmp_ps(fu, plo, _CMP_GE_OQ),   \
                                                                      _mm256_cmp_ps(fu, phx, _CMP_LE_OQ)),  \
                                                        _mm256_and_ps(_mm256_cmp_ps(fv, plo, _CMP_GE_OQ),   \
                                                                      _mm256_cmp_ps(fv, phy, _CMP_LE_OQ)))) == 0xFF) { \
                gimg = padded;                                                                           \
                gstep = pstride;                                                                         \
                gpad = pad;                                                                              \
            }                                                                                            \
        }                                                                                                \
        if (gimg != NULL) {                                                                              \
            for (int k = 0; k < 8; k++) {                                                                \
                ZERO                                                                                     \
                const uint8_t *p = gimg + (IY[k] - 1 + gpad) * gstep + (Py_ssize_t)(IX[k] - 1 + gpad) * 4; \
                for (int j = 0; j < 4; j++, p += gstep) {                                                \
                    __m128i px = _mm_loadu_si128((const __m128i *)p);                                    \
                    ROW(px, WY[j][k])                                                                    \
                }                                                                                        \
                __m128 r4;                                                                               \
                SUM(r4, k)                                                                               \
                __m128i q = _mm_cvtps_epi32(r4);                                                         \
                q = _mm_packus_epi16(_mm_packs_epi32(q, q), q);                                          \
                uint32_t b4 = (uint32_t)_mm_cvtsi128_si32(q);                                            \
                uint8_t *o = out + 3 * (i0 + k);                                                         \
                if (i0 + k + 1 < n) {                                                                    \
                    memcpy(o, &b4, 4);                                                                   \
                } else {                                                                                 \
                    o[0] = (uint8_t)b4;                                                                  \
                    o[1] = (uint8_t)(b4 >> 8);                                                           \
                    o[2] = (uint8_t)(b4 >> 16);                                                          \
                }                                                                                        \
            }                                                                                            \
            continue;                                                                                    \
        }                                                                                                \
        for (int k = 0; k < cnt; k++) {                                                                  \
            int ix = IX[k] - 1, iy = IY[k] - 1; /* top-left tap of the 4x4 footprint */                  \
            ZERO                                                                                         \
            const uint8_t *p = NULL; /* the footprint's top-left pixel when it lies in one image */     \
            Py_ssize_t pstep = stride;                                                                   \
            if (ix >= 0 && ix + 3 < W && iy >= 0 && iy + 3 < H) {                                        \
                p = base + iy * stride + (Py_ssize_t)ix * 4;                                             \
            } else {                                                                                     \
                if (padded == NULL)                                                                      \
                    return i0 + k; /* the caller builds the padded copy and resumes here */             \
                ix += pad;                                                                               \
                iy += pad;                                                                               \
                if (ix >= 0 && ix + 3 < Wp && iy >= 0 && iy + 3 < Hp) {                                  \
                    p = padded + iy * pstride + (Py_ssize_t)ix * 4;                                      \
                    pstep = pstride;                                                                     \
                }                                                                                        \
            }                                                                                            \
            if (p != NULL) {                                                                             \
                for (int j = 0; j < 4; j++, p += pstep) {                                                \
                    __m128i px = _mm_loadu_si128((const __m128i *)p);                                    \
                    ROW(px, WY[j][k])                                                                    \
                }                                                                                        \
            } else { /* beyond the padded copy: clamp each tap to it (border replicate) */              \
                int cx[4];                                                                               \
                for (int q = 0; q < 4; q++) {                                                            \
                    int c = ix + q;                                                                      \
                    cx[q] = c < 0 ? 0 : (c >= Wp ? Wp - 1 : c);                                          \
                }                                                                                        \
                for (int j = 0; j < 4; j++) {                                                            \
                    int r = iy + j;                                                                      \
                    r = r < 0 ? 0 : (r >= Hp ? Hp - 1 : r);                                              \
                    const uint8_t *row = padded + r * pstride;                                           \
                    uint32_t p0, p1, p2, p3;                                                             \
                    memcpy(&p0, row + 4 * cx[0], 4);                                                     \
                    memcpy(&p1, row + 4 * cx[1], 4);                                                     \
                    memcpy(&p2, row + 4 * cx[2], 4);                                                     \
                    memcpy(&p3, row + 4 * cx[3], 4);                                                     \
                    __m128i px = _mm_setr_epi32((int)p0, (int)p1, (int)p2, (int)p3);                     \
                    ROW(px, WY[j][k])                                                                    \
                }                                                                                        \
            }                                                                                            \
            __m128 r4;                                                                                   \
            SUM(r4, k)                                                                                   \
            __m128i q = _mm_cvtps_epi32(r4); /* round to nearest even, then saturate to 0..255 */       \
            q = _mm_packus_epi16(_mm_packs_epi32(q, q), q);                                              \
            uint32_t b4 = (uint32_t)_mm_cvtsi128_si32(q);                                                \
            uint8_t *o = out + 3 * (i0 + k);                                                             \
            if (i0 + k + 1 < n) { /* one 4-byte store: its 4th byte is the next point's, written next */ \
                memcpy(o, &b4, 4);                                                                       \
            } else {                                                                                     \
                o[0] = (uint8_t)b4;                                                                      \
                o[1] = (uint8_t)(b4 >> 8);                                                               \
                o[2] = (uint8_t)(b4 >> 16);                                                              \
            }                                                                                            \
        }                                                                                                \
    }                                                                                                    \
    return n;                                                                                            \
}

/* AVX2: a footprint row is 16 values, two 8-float accumulators */
#define FS_AVX2_ZERO __m256 acc01 = _mm256_setzero_ps(), acc23 = _mm256_setzero_ps();
#define FS_AVX2_ROW(px, wy)                                                                               \
    {                                                                                                    \
        __m256 w_ = _mm256_set1_ps(wy);                                                                  \
        acc01 = _mm256_fmadd_ps(w_, _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(px)), acc01);                \
        acc23 = _mm256_fmadd_ps(w_, _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(_mm_srli_si128(px, 8))), acc23); \
    }
#define FS_AVX2_SUM(r4, k)                                                                                \
    {                                                                                                    \
        __m256 w01 = _mm256_set_m128(_mm_set1_ps(WX[1][k]), _mm_set1_ps(WX[0][k]));                      \
        __m256 w23 = _mm256_set_m128(_mm_set1_ps(WX[3][k]), _mm_set1_ps(WX[2][k]));                      \
        __m256 s_ = _mm256_fmadd_ps(acc23, w23, _mm256_mul_ps(acc01, w01));                              \
        r4 = _mm_add_ps(_mm256_castps256_ps128(s_), _mm256_extractf128_ps(s_, 1));                       \
    }
FS_DEFINE_CUBIC(cubic_avx2, "avx2,fma", FS_AVX2_ZERO, FS_AVX2_ROW, FS_AVX2_SUM)

/* AVX-512: a footprint row is one 16-float register (half the instructions per row); the sum
 * is AVX2's on the register's halves, so both variants give bit-identical results */
#define FS_AVX512_ZERO __m512 acc = _mm512_setzero_ps();
#define FS_AVX512_ROW(px, wy) acc = _mm512_fmadd_ps(_mm512_set1_ps(wy), _mm512_cvtepi32_ps(_mm512_cvtepu8_epi32(px)), acc);
#define FS_AVX512_SUM(r4, k)                                                                              \
    {                                                                                                    \
        __m256 acc01 = _mm512_castps512_ps256(acc);                                                      \
        __m256 acc23 = _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(acc), 1));               \
        FS_AVX2_SUM(r4, k)                                                                               \
    }
FS_DEFINE_CUBIC(cubic_avx512, "avx512f,avx2,fma", FS_AVX512_ZERO, FS_AVX512_ROW, FS_AVX512_SUM)
#endif

/* ---------------------------------------------------------------------------------------
 * Pose refinement: Levenberg-Marquardt on the sum of squared reprojection errors of n points
 * (no distortion), the objective of cv2.solvePnPRefineLM, with an analytic Jacobian and a
 * rotation update R <- exp([w]x) R. Plain C (any CPU): ~50x cheaper than the OpenCV call,
 * whose per-iteration overhead dominates for 50 landmarks.
 */
static double reproj(const double *X, const double *x, int n, const double *K, const double *R, const double *t,
                     double *r)
{
    double cost = 0.0;
    for (int i = 0; i < n; i++) {
        const double *P = X + 3 * i;
        double a = R[0] * P[0] + R[1] * P[1] + R[2] * P[2] + t[0];
        double b = R[3] * P[0] + R[4] * P[1] + R[5] * P[2] + t[1];
        double c = R[6] * P[0] + R[7] * P[1] + R[8] * P[2] + t[2];
        double ru = K[0] * a / c + K[2] - x[2 * i], rv = K[1] * b / c + K[3] - x[2 * i + 1];
        if (r) {
            r[2 * i] = ru;
            r[2 * i + 1] = rv;
        }
        cost += ru * ru + rv * rv;
    }
    return cost;
}

static void rotate(const double *w, const double *R, double *out)
{ /* out = exp([w]x) R (Rodrigues) */
    double th = sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
    double E[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
    if (th > 1e-15) {
        double k0 = w[0] / th, k1 = w[1] / th, k2 = w[2] / th, s = sin(th), c1 = 1.0 - cos(th);
        double Kx[9] = {0, -k2, k1, k2, 0, -k0, -k1, k0, 0};
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                double kk = 0.0;
                for (int m = 0; m < 3; m++)
                    kk += Kx[3 * i + m] * Kx[3 * m + j];
                E[3 * i + j] += s * Kx[3 * i + j] + c1 * kk;
            }
    }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            out[3 * i + j] = E[3 * i] * R[j] + E[3 * i + 1] * R[3 + j] + E[3 * i + 2] * R[6 + j];
}

static int solve6(double *A, double *b)
{ /* A x = b for symmetric positive definite 6x6 A (Cholesky, in place); 0 if not SPD */
    for (int j = 0; j < 6; j++) {
        double d = A[6 * j + j];
        for (int k = 0; k < j; k++)
            d -= A[6 * j + k] * A[6 * j + k];
        if (!(d > 0.0))
            return 0;
        d = sqrt(d);
        A[6 * j + j] = d;
        for (int i = j + 1; i < 6; i++) {
            double v = A[6 * i + j];
            for (int k = 0; k < j; k++)
                v -= A[6 * i + k] * A[6 * j + k];
            A[6 * i + j] = v / d;
        }
    }
    for (int i = 0; i < 6; i++) {
        double v = b[i];
        for (int k = 0; k < i; k++)
            v -= A[6 * i + k] * b[k];
        b[i] = v / A[6 * i + i];
    }
    for (int i = 5; i >= 0; i--) {
        double v = b[i];
        for (int k = i + 1; k < 6; k++)
            v -= A[6 * k + i] * b[k];
        b[i] = v / A[6 * i + i];
    }
    return 1;
}

static int refine_pose_c(const double *X, const double *x, int n, const double *K, double *R, double *t, int max_iter,
                         double eps)
{
    double cost = reproj(X, x, n, K, R, t, NULL), lambda = 1e-3;
    int it = 0;
    for (; it < max_iter; it++) {
        double H[36] = {0}, g[6] = {0};
        for (int i = 0; i < n; i++) {
            const double *P = X + 3 * i;
            double q0 = R[0] * P[0] + R[1] * P[1] + R[2] * P[2], q1 = R[3] * P[0] + R[4] * P[1] + R[5] * P[2];
            double q2 = R[6] * P[0] + R[7] * P[1] + R[8] * P[2];
            double a = q0 + t[0], b = q1 + t[1], c = q2 + t[2], iz = 1.0 / c;
            double ru = K[0] * a * iz + K[2] - x[2 * i], rv = K[1] * b * iz + K[3] - x[2 * i + 1];
            /* d(a,b,c)/dw = -[q]x, d(a,b,c)/dt = I; du = fx (da/c - a dc/c^2), dv likewise */
            double du[3] = {K[0] * iz, 0.0, -K[0] * a * iz * iz}, dv[3] = {0.0, K[1] * iz, -K[1] * b * iz * iz};
            double Ju[6], Jv[6];
            /* -[q]x = [[0, q2, -q1], [-q2, 0, q0], [q1, -q0, 0]] */
            Ju[0] = du[1] * -q2 + du[2] * q1;
            Ju[1] = du[0] * q2 + du[2] * -q0;
            Ju[2] = du[0] * -q1 + du[1] * q0;
            Jv[0] = dv[1] * -q2 + dv[2] * q1;
            Jv[1] = dv[0] * q2 + dv[2] * -q0;
            Jv[2] = dv[0] * -q1 + dv[1] * q0;
            for (int k = 0; k < 3; k++) {
                Ju[3 + k] = du[k];
                Jv[3 + k] = dv[k];
            }
            for (int r = 0; r < 6; r++) {
                g[r] += Ju[r] * ru + Jv[r] * rv;
                for (int c2 = 0; c2 <= r; c2++)
                    H[6 * r + c2] += Ju[r] * Ju[c2] + Jv[r] * Jv[c2];
            }
        }
        for (int r = 0; r < 6; r++)
            for (int c2 = r + 1; c2 < 6; c2++)
                H[6 * r + c2] = H[6 * c2 + r];
        int accepted = 0;
        while (!accepted) {
            double A[36], d[6];
            for (int k = 0; k < 36; k++)
                A[k] = H[k];
            for (int k = 0; k < 6; k++) {
                A[7 * k] += lambda * (H[7 * k] > 1e-12 ? H[7 * k] : 1e-12);
                d[k] = -g[k];
            }
            if (!solve6(A, d)) {
                lambda *= 10.0;
                if (lambda > 1e12)
                    return it;
                continue;
            }
            double Rn[9], tn[3] = {t[0] + d[3], t[1] + d[4], t[2] + d[5]};
            rotate(d, R, Rn);
            double cn = reproj(X, x, n, K, Rn, tn, NULL);
            if (cn <= cost) {
                double drop = cost - cn;
                memcpy(R, Rn, sizeof Rn);
                memcpy(t, tn, sizeof tn);
                cost = cn;
                lambda = lambda / 10.0 > 1e-12 ? lambda / 10.0 : 1e-12;
                accepted = 1;
                double step = 0.0;
                for (int k = 0; k < 6; k++)
                    step += d[k] * d[k];
                if (drop <= eps * cost || step < 1e-24)
                    return it + 1;
            } else {
                lambda *= 10.0;
                if (lambda > 1e12)
                    return it + 1; /* no descent left: a minimum to working precision */
            }
        }
    }
    return it;
}

PyDoc_STRVAR(refine_pose_doc,
"refine_pose(X, x, K, R, t, max_iter, eps) -> int\n\n"
"Levenberg-Marquardt refinement of the camera pose R (3x3, float64, row-major; updated in place)\n"
"and t (3, float64; in place) minimizing the squared reprojection error of the float64 points X\n"
"(n x 3) against the pixels x (n x 2) with intrinsics K = (fx, fy, cx, cy). Stops after max_iter\n"
"iterations or when an iteration lowers the cost by less than eps of it. Returns (iterations,\n"
"mean reprojection error in pixels).");

static PyObject *refine_pose(PyObject *self, PyObject *args)
{
    Py_buffer X, x, K, R, t;
    int max_iter;
    double eps;
    if (!PyArg_ParseTuple(args, "y*y*y*w*w*id", &X, &x, &K, &R, &t, &max_iter, &eps))
        return NULL;
    PyObject *result = NULL;
    Py_ssize_t n = X.len / (3 * (Py_ssize_t)sizeof(double));
    if (X.len % (3 * sizeof(double)) || x.len != n * 2 * (Py_ssize_t)sizeof(double) || n < 3 ||
        K.len != 4 * (Py_ssize_t)sizeof(double) || R.len != 9 * (Py_ssize_t)sizeof(double) ||
        t.len != 3 * (Py_ssize_t)sizeof(double) || n > 1000000) {
        PyErr_SetString(PyExc_ValueError, "facesynth._kernels.refine_pose: buffer sizes do not match");
    } else {
        int it = refine_pose_c((const double *)X.buf, (const double *)x.buf, (int)n, (const double *)K.buf,
                               (double *)R.buf, (double *)t.buf, max_iter, eps);
        /* the mean (not squared) reprojection error of the result, in pixels */
        const double *Xp = X.buf, *xp = x.buf, *Kp = K.buf, *Rp = R.buf, *tp = t.buf;
        double err = 0.0;
        for (Py_ssize_t i = 0; i < n; i++) {
            double r2[2];
            reproj(Xp + 3 * i, xp + 2 * i, 1, Kp, Rp, tp, r2);
            err += sqrt(r2[0] * r2[0] + r2[1] * r2[1]);
        }
        result = Py_BuildValue("id", it, err / (double)n);
    }
    PyBuffer_Release(&X);
    PyBuffer_Release(&x);
    PyBuffer_Release(&K);
    PyBuffer_Release(&R);
    PyBuffer_Release(&t);
    return result;
}

/* The best kernel this CPU runs: 2 AVX-512, 1 AVX2 + FMA, 0 none */
static int isa_level(void)
{
#if FS_X86
    __builtin_cpu_init();
    if (!(__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")))
        return 0;
    return __builtin_cpu_supports("avx512f") ? 2 : 1;
#else
    return 0;
#endif
}

static int available(void) { return isa_level() > 0; }

/* ---------------------------------------------------------------------------------------
 * Soft symmetry (functional.symmetry_weights and soft_symmetry's blend), plain C: numpy needs
 * some 25 passes over the points for the weights, OpenCV a remap and a uint8 blend for the
 * mirror; here each is one pass.
 */
/* round to nearest, ties to even (as OpenCV's saturate_cast / cvRound), without a libm call */
static inline int round_even(float x)
{
#if FS_X86
    return _mm_cvt_ss2si(_mm_set_ss(x));
#else
    return (int)lrintf(x);
#endif
}

/* a BGRA pixel as 4 floats, and back (rounded to nearest even, saturated) */
#if FS_X86
typedef __m128 px4;
static inline px4 px_load3(const uint8_t *q) { return _mm_setr_ps(q[0], q[1], q[2], 255.0f); }
static inline px4 px_lerp(px4 a, px4 b, float t)
{
    return _mm_add_ps(_mm_mul_ps(a, _mm_set1_ps(1.0f - t)), _mm_mul_ps(b, _mm_set1_ps(t)));
}
static inline px4 px_load4(const uint8_t *q)
{
    uint32_t b4;
    memcpy(&b4, q, 4);
    return _mm_cvtepi32_ps(_mm_unpacklo_epi16(_mm_unpacklo_epi8(_mm_cvtsi32_si128((int)b4), _mm_setzero_si128()),
                                              _mm_setzero_si128()));
}
static inline px4 px_mix(px4 m, float a, px4 q, float b)
{
    return _mm_add_ps(_mm_mul_ps(m, _mm_set1_ps(a)), _mm_mul_ps(q, _mm_set1_ps(b)));
}
static inline px4 px_div(px4 v, float d) { return _mm_div_ps(v, _mm_set1_ps(d)); }
static inline void px_store(uint8_t *o, px4 v)
{
    __m128i q = _mm_cvtps_epi32(v);
    q = _mm_packus_epi16(_mm_packs_epi32(q, q), q);
    uint32_t b4 = (uint32_t)_mm_cvtsi128_si32(q);
    memcpy(o, &b4, 4);
}
#else
typedef struct { float v[4]; } px4;
static inline px4 px_load3(const uint8_t *q) { return (px4){{q[0], q[1], q[2], 255.0f}}; }
static inline px4 px_lerp(px4 a, px4 b, float t)
{
    px4 r;
    for (int c = 0; c < 4; c++)
        r.v[c] = a.v[c] * (1.0f - t) + b.v[c] * t;
    return r;
}
static inline px4 px_load4(const uint8_t *q) { return (px4){{q[0], q[1], q[2], q[3]}}; }
static inline px4 px_mix(px4 m, float a, px4 q, float b)
{
    px4 r;
    for (int c = 0; c < 4; c++)
        r.v[c] = m.v[c] * a + q.v[c] * b;
    return r;
}
static inline px4 px_div(px4 v, float d)
{
    for (int c = 0; c < 4; c++)
        v.v[c] /= d;
    return v;
}
static inline void px_store(uint8_t *o, px4 v)
{
    for (int c = 0; c < 4; c++) {
        int r = (int)lrintf(v.v[c]);
        o[c] = (uint8_t)(r < 0 ? 0 : (r > 255 ? 255 : r));
    }
}
#endif

static inline float smoothstep(float e0, float e1, float x)
{
    float d = e1 - e0;
    float t = (x - e0) * (1.0f / (d > 1e-6f ? d : 1e-6f));
    t = t < 0.0f ? 0.0f : (t > 1.0f ? 1.0f : t);
    return t * t * (3.0f - 2.0f * t);
}

static inline float facing(const float *P, const float *nrm, float PP, float nP, const float *C, float CC)
{
    float d2 = PP - 2.0f * (P[0] * C[0] + P[1] * C[1] + P[2] * C[2]) + CC;
    d2 = d2 > 1e-6f ? d2 : 1e-6f;
    return (nrm[0] * C[0] + nrm[1] * C[1] + nrm[2] * C[2] - nP) / sqrtf(d2);
}

PyDoc_STRVAR(symmetry_weights_doc,
"symmetry_weights(P, n, PP, nP, keep, cx, cy, cz, lo, hi, dp, dm, tol, out) -> None\n\n"
"The mirror weight of each of N points (functional.symmetry_weights): P, n float32 (N, 3) points and\n"
"normals (mm), PP = |P|^2, nP = n.P, keep float32 (N,); (cx, cy, cz) the camera centre; lo, hi the\n"
"facing ramp; dp, dm float32 (N,) depth behind the occluders of each point and its mirror (None:\n"
"no occlusion test) with ramp tol..2 tol. Writes float32 (N,) out.");

static PyObject *symmetry_weights(PyObject *self, PyObject *args)
{
    Py_buffer P, nb, PP, nP, keep, out, dp = {0}, dm = {0};
    PyObject *dp_obj, *dm_obj;
    float cx, cy, cz, lo, hi, tol;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*fffffOOfw*", &P, &nb, &PP, &nP, &keep, &cx, &cy, &cz, &lo, &hi, &dp_obj,
                          &dm_obj, &tol, &out))
        return NULL;
    PyObject *result = NULL;
    int occ = dp_obj != Py_None && dm_obj != Py_None;
    if (occ && (PyObject_GetBuffer(dp_obj, &dp, PyBUF_C_CONTIGUOUS) < 0 ||
                PyObject_GetBuffer(dm_obj, &dm, PyBUF_C_CONTIGUOUS) < 0))
        goto done;
    Py_ssize_t n = keep.len / 4;
    if (keep.len % 4 || P.len != 12 * n || nb.len != 12 * n || PP.len != 4 * n || nP.len != 4 * n ||
        out.len != 4 * n || (occ && (dp.len != 4 * n || dm.len != 4 * n))) {
        PyErr_SetString(PyExc_ValueError, "facesynth._kernels.symmetry_weights: buffer sizes do not match");
        goto done;
    }
    {
        const float *Pp = P.buf, *np_ = nb.buf, *PPp = PP.buf, *nPp = nP.buf, *kp = keep.buf;
        const float *dpp = occ ? dp.buf : NULL, *dmp = occ ? dm.buf : NULL;
        float *o = out.buf;
        const float C[3] = {cx, cy, cz}, Cm[3] = {-cx, cy, cz};
        const float CC = cx * cx + cy * cy + cz * cz;
        Py_BEGIN_ALLOW_THREADS
        /* two loops without branches inside, so the compiler vectorizes them */
        if (!occ) {
            for (Py_ssize_t i = 0; i < n; i++) {
                float bad_p = 1.0f - smoothstep(lo, hi, facing(Pp + 3 * i, np_ + 3 * i, PPp[i], nPp[i], C, CC));
                float bad_m = 1.0f - smoothstep(lo, hi, facing(Pp + 3 * i, np_ + 3 * i, PPp[i], nPp[i], Cm, CC));
                o[i] = bad_p - bad_m;
            }
        } else {
            for (Py_ssize_t i = 0; i < n; i++) {
                float bad_p = 1.0f - smoothstep(lo, hi, facing(Pp + 3 * i, np_ + 3 * i, PPp[i], nPp[i], C, CC));
                float bad_m = 1.0f - smoothstep(lo, hi, facing(Pp + 3 * i, np_ + 3 * i, PPp[i], nPp[i], Cm, CC));
                float hp = smoothstep(tol, 2.0f * tol, dpp[i]), hm = smoothstep(tol, 2.0f * tol, dmp[i]);
                bad_p = bad_p > hp ? bad_p : hp;
                bad_m = bad_m > hm ? bad_m : hm;
                o[i] = bad_p - bad_m;
            }
        }
        for (Py_ssize_t i = 0; i < n; i++) {
            float w = o[i];
            w = w < 0.0f ? 0.0f : (w > 1.0f ? 1.0f : w);
            o[i] = w * kp[i];
        }
        Py_END_ALLOW_THREADS
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&P);
    PyBuffer_Release(&nb);
    PyBuffer_Release(&PP);
    PyBuffer_Release(&nP);
    PyBuffer_Release(&keep);
    PyBuffer_Release(&out);
    if (dp.obj != NULL)
        PyBuffer_Release(&dp);
    if (dm.obj != NULL)
        PyBuffer_Release(&dm);
    return result;
}

PyDoc_STRVAR(mirror_blend_doc,
"mirror_blend(view, H, W, y0, y1, x0, x1, wmap, keep_map, mirror_xy) -> None\n\n"
"In place on uint8 (H, W, 3) view, over rows y0..y1 and columns x0..x1: each pixel with weight\n"
"w = wmap * keep_map > 0 becomes (1 - w) view + w view[mirror] (rounded), mirror = the nearest pixel\n"
"to mirror_xy (float32 (H, W, 2); outside the view reads black), as cv2.remap(INTER_NEAREST) +\n"
"cv2.blendLinear do. wmap: float32 (y1 - y0, x1 - x0); keep_map: float32 (H, W).");

static PyObject *mirror_blend(PyObject *self, PyObject *args)
{
    Py_buffer view, wmap, keep, mir;
    int H, W, y0, y1, x0, x1;
    if (!PyArg_ParseTuple(args, "w*iiiiiiy*y*y*", &view, &H, &W, &y0, &y1, &x0, &x1, &wmap, &keep, &mir))
        return NULL;
    PyObject *result = NULL;
    if (H < 1 || W < 1 || view.len != (Py_ssize_t)H * W * 3 || y0 < 0 || y1 > H || y0 > y1 || x0 < 0 || x1 > W ||
        x0 > x1 || wmap.len != (Py_ssize_t)(y1 - y0) * (x1 - x0) * 4 || keep.len != (Py_ssize_t)H * W * 4 ||
        mir.len != (Py_ssize_t)H * W * 8) {
        PyErr_SetString(PyExc_ValueError, "facesynth._kernels.mirror_blend: buffer sizes do not match");
        goto done;
    }
    {
        uint8_t *v = view.buf;
        const float *wm = wmap.buf, *kp = keep.buf, *mx = mir.buf;
        const int bw = x1 - x0;
        /* the mirrors read the view as it was before any pixel changed (as a remap would) */
        uint8_t *src = PyMem_RawMalloc((size_t)H * W * 3);
        if (src == NULL) {
            PyErr_NoMemory();
            goto done;
        }
        memcpy(src, v, (size_t)H * W * 3);
        Py_BEGIN_ALLOW_THREADS
        for (int y = y0; y < y1; y++) {
            for (int x = x0; x < x1; x++) {
                Py_ssize_t i = (Py_ssize_t)y * W + x;
                float w = wm[(Py_ssize_t)(y - y0) * bw + (x - x0)] * kp[i];
                if (!(w > 0.0f))
                    continue; /* exactly unchanged: the eyes, and everything the weights leave */
                int mxi = round_even(mx[2 * i]), myi = round_even(mx[2 * i + 1]);
                const uint8_t black[3] = {0, 0, 0};
                const uint8_t *m = (mxi >= 0 && mxi < W && myi >= 0 && myi < H) ? src + ((Py_ssize_t)myi * W + mxi) * 3
                                                                                 : black;
                float w1 = 1.0f - w, den = w1 + w + 1e-5f;
                uint8_t q[4];
                px_store(q, px_div(px_mix(px_load3(src + 3 * i), w1, px_load3(m), w), den));
                memcpy(v + 3 * i, q, 3);
            }
        }
        Py_END_ALLOW_THREADS
        PyMem_RawFree(src);
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&view);
    PyBuffer_Release(&wmap);
    PyBuffer_Release(&keep);
    PyBuffer_Release(&mir);
    return result;
}

/* ---------------------------------------------------------------------------------------
 * Input preparation (plain C, any CPU): the black-border mask, the smooth pad and the 1/8 block
 * means of facesynth.functional, each in one call instead of many numpy/OpenCV passes, which
 * on a 250 x 250 photo cost more in call overhead than in work.
 */

/* d[i] |= s[i] for i < n (its own function so that GCC vectorizes it) */
static void or_into(uint8_t *restrict d, const uint8_t *restrict s, Py_ssize_t n)
{
    for (Py_ssize_t i = 0; i < n; i++)
        d[i] |= s[i];
}

/* d[i] = max(s[i], s[i + 1], s[i + 2]) for i < n */
static void max3_bytes(const uint8_t *restrict s, Py_ssize_t n, uint8_t *restrict d)
{
    for (Py_ssize_t i = 0; i < n; i++) {
        uint8_t a = s[i] > s[i + 1] ? s[i] : s[i + 1];
        d[i] = a > s[i + 2] ? a : s[i + 2];
    }
}

/* d[i] = s[i] <= v */
static void at_most(const uint8_t *restrict s, Py_ssize_t n, uint8_t v, uint8_t *restrict d)
{
    for (Py_ssize_t i = 0; i < n; i++)
        d[i] = s[i] <= v;
}

/* d[i] = a[i] & b[i] */
static void and_into(uint8_t *restrict d, const uint8_t *restrict a, const uint8_t *restrict b, Py_ssize_t n)
{
    for (Py_ssize_t i = 0; i < n; i++)
        d[i] = a[i] & b[i];
}

/* d[i] |= a[i] & b[i] */
static void and_or_into(uint8_t *restrict d, const uint8_t *restrict a, const uint8_t *restrict b, Py_ssize_t n)
{
    for (Py_ssize_t i = 0; i < n; i++)
        d[i] |= a[i] & b[i];
}

/* out = square dilation of the 0/1 mask m (H x W) by r px (out-of-image pixels ignored, as
 * cv2.dilate); tmp: H x W scratch. Each pass ORs whole shifted copies of the image (long
 * vectorized runs); the horizontal one then redoes the r columns at each side of a row, where
 * the shifted copy wrapped into the neighbouring row. */
static void dilate_square(const uint8_t *restrict m, int H, int W, int r, uint8_t *restrict tmp,
                          uint8_t *restrict out)
{
    const Py_ssize_t n = (Py_ssize_t)H * W;
    memcpy(tmp, m, n);
    for (int k = 1; k <= r && k < W; k++) {
        or_into(tmp + k, m, n - k);
        or_into(tmp, m + k, n - k);
    }
    for (int y = 0; y < H; y++) {
        const uint8_t *s = m + (Py_ssize_t)y * W;
        uint8_t *d = tmp + (Py_ssize_t)y * W;
        for (int x = 0; x < W; x++) {
            if (x == r && x < W - r) {
                x = W - r - 1; /* the middle of the row is right */
                continue;
            }
            int x0 = x - r < 0 ? 0 : x - r, x1 = x + r >= W ? W - 1 : x + r;
            uint8_t v = 0;
            for (int q = x0; q <= x1; q++)
                v |= s[q];
            d[x] = v;
        }
    }
    memcpy(out, tmp, n);
    for (int k = 1; k <= r && k < H; k++) {
        or_into(out + (Py_ssize_t)k * W, tmp, n - (Py_ssize_t)k * W);
        or_into(out, tmp + (Py_ssize_t)k * W, n - (Py_ssize_t)k * W);
    }
}

static inline uint8_t brightest(const uint8_t *p)
{
    uint8_t m = p[0] > p[1] ? p[0] : p[1];
    return m > p[2] ? m : p[2];
}

/* 1 and the mask in out (0/1, H x W), 0 when there is none (out untouched), -1 out of memory */
static int border_mask_c(const uint8_t *img, int H, int W, int thr, int weak, int reach, int frame, int grow,
                         uint8_t *out)
{
    int edge = 0; /* a dark pixel on the border at all? (most photos stop here) */
    for (int x = 0; x < W && !edge; x++)
        edge = brightest(img + 3 * x) <= thr || brightest(img + 3 * ((Py_ssize_t)(H - 1) * W + x)) <= thr;
    for (int y = 0; y < H && !edge; y++)
        edge = brightest(img + 3 * (Py_ssize_t)y * W) <= thr || brightest(img + 3 * ((Py_ssize_t)y * W + W - 1)) <= thr;
    if (!edge)
        return 0;
    const Py_ssize_t n = (Py_ssize_t)H * W;
    const int hh = (H + 1) / 2, hw = (W + 1) / 2;
    const Py_ssize_t nh = (Py_ssize_t)hh * hw;
    /* scratch: the flood fill's stack, 4 (H, W) maps, the half-resolution grid and its fill
     * (`half` doubles as a 3W-byte row buffer before it is used) */
    const Py_ssize_t nhb = nh > 3 * (Py_ssize_t)W ? nh : 3 * (Py_ssize_t)W;
    int32_t *stack = PyMem_RawMalloc(sizeof(int32_t) * (size_t)nh + (size_t)(4 * n + nhb + nh));
    if (stack == NULL)
        return -1;
    uint8_t *strong = (uint8_t *)(stack + nh), *dark = strong + n, *mask = dark + n, *tmp = mask + n,
            *half = tmp + n, *seen = half + nhb;
    for (int y = 0; y < H; y++) {
        /* brightest channel: a max over 3 consecutive bytes of the row (vectorized), read at
         * every third byte; then the two thresholds (vectorized) */
        const uint8_t *row = img + (Py_ssize_t)y * W * 3;
        max3_bytes(row, 3 * (Py_ssize_t)W - 2, half);
        uint8_t *sr = strong + (Py_ssize_t)y * W, *dr = dark + (Py_ssize_t)y * W;
        for (int x = 0; x < W; x++)
            mask[x] = half[3 * x];
        at_most(mask, W, (uint8_t)thr, sr);
        at_most(mask, W, (uint8_t)weak, dr);
    }
    /* a max-pooled half-resolution copy (cell (i, j) = rows 2i-1..2i, cols 2j-1..2j: a 2x2
     * cv2.dilate sampled at even pixels), whose 8-connected regions touching the border are the
     * wedges: a flood fill from the border cells */
    for (int i = 0; i < hh; i++) {
        /* rows 2i-1 and 2i OR-ed into tmp, then pairs of columns */
        const int y0 = 2 * i - 1 < 0 ? 0 : 2 * i - 1, y1 = 2 * i < H ? 2 * i : H - 1;
        memcpy(tmp, strong + (Py_ssize_t)y0 * W, W);
        if (y1 != y0)
            or_into(tmp, strong + (Py_ssize_t)y1 * W, W);
        uint8_t *hr = half + (Py_ssize_t)i * hw;
        hr[0] = tmp[0];
        for (int j = 1; j < hw; j++)
            hr[j] = tmp[2 * j - 1] | (2 * j < W ? tmp[2 * j] : 0);
    }
    memset(seen, 0, nh);
    Py_ssize_t top = 0, found = 0;
    for (int i = 0; i < hh; i++)
        for (int j = 0; j < hw; j++) {
            Py_ssize_t c = (Py_ssize_t)i * hw + j;
            if ((i == 0 || i == hh - 1 || j == 0 || j == hw - 1) && half[c] && !seen[c]) {
                seen[c] = 1;
                stack[top++] = (int32_t)c;
            }
        }
    while (top > 0) {
        int32_t c = stack[--top];
        found++;
        int i = c / hw, j = c % hw;
        for (int di = -1; di <= 1; di++)
            for (int dj = -1; dj <= 1; dj++) {
                int a = i + di, b = j + dj;
                if (a < 0 || a >= hh || b < 0 || b >= hw)
                    continue;
                Py_ssize_t q = (Py_ssize_t)a * hw + b;
                if (half[q] && !seen[q]) {
                    seen[q] = 1;
                    stack[top++] = (int32_t)q;
                }
            }
    }
    if (found == 0) {
        PyMem_RawFree(stack);
        return 0;
    }
    for (int y = 0; y < H; y++) {
        if (!(y & 1)) { /* this half row's cells, one per pixel column */
            const uint8_t *sr = seen + (Py_ssize_t)(y >> 1) * hw;
            for (int x = 0; x < W; x++)
                tmp[x] = sr[x >> 1];
        }
        and_into(mask + (Py_ssize_t)y * W, tmp, strong + (Py_ssize_t)y * W, W);
    }
    /* reach into the weakly dark pixels next to a wedge (its JPEG-noisy edge), then the dark
     * seams of the outermost `frame` px */
    dilate_square(mask, H, W, reach, tmp, out);
    for (int y = 0; y < H; y++) {
        Py_ssize_t o = (Py_ssize_t)y * W;
        if (y < frame || y >= H - frame) {
            or_into(mask + o, dark + o, W);
            continue;
        }
        and_or_into(mask + o, out + o, dark + o, W);
        for (int x = 0; x < frame && x < W; x++) {
            mask[o + x] |= dark[o + x];
            mask[o + W - 1 - x] |= dark[o + W - 1 - x];
        }
    }
    if (grow > 0)
        dilate_square(mask, H, W, grow, tmp, out);
    else
        memcpy(out, mask, n);
    PyMem_RawFree(stack);
    return 1;
}

PyDoc_STRVAR(black_border_mask_doc,
"black_border_mask(image, H, W, threshold, weak, reach, frame, grow, out) -> bool\n\n"
"The mask of facesynth.functional.black_border_mask for the uint8 (H, W, 3) image, written 0/1 to\n"
"out (uint8 (H, W)); False (out untouched) when there is none.");

static PyObject *black_border_mask(PyObject *self, PyObject *args)
{
    Py_buffer img, out;
    int H, W, thr, weak, reach, frame, grow;
    if (!PyArg_ParseTuple(args, "y*iiiiiiiw*", &img, &H, &W, &thr, &weak, &reach, &frame, &grow, &out))
        return NULL;
    PyObject *result = NULL;
    if (H < 1 || W < 1 || img.len != (Py_ssize_t)H * W * 3 || out.len != (Py_ssize_t)H * W || reach < 0 ||
        frame < 0 || grow < 0) {
        PyErr_SetString(PyExc_ValueError, "facesynth._kernels.black_border_mask: buffer sizes do not match");
        goto done;
    }
    int r;
    Py_BEGIN_ALLOW_THREADS
    r = border_mask_c(img.buf, H, W, thr, weak, reach, frame, grow, out.buf);
    Py_END_ALLOW_THREADS
    if (r < 0)
        PyErr_NoMemory();
    else
        result = PyBool_FromLong(r);
done:
    PyBuffer_Release(&img);
    PyBuffer_Release(&out);
    return result;
}

/* OpenCV's borderInterpolate for BORDER_REFLECT_101 */
static inline int reflect101(int i, int n)
{
    if (n == 1)
        return 0;
    while (i < 0 || i >= n)
        i = i < 0 ? -i : 2 * n - 2 - i;
    return i;
}

/* o[X] for X in [x0, x1): the far field between the scaled rows A and B (weight t of B) */
static void far_row(const px4 *A, const px4 *B, float t, int x0, int x1, uint8_t *o)
{
    int X = x0;
#if FS_X86
    const __m128 ta = _mm_set1_ps(1.0f - t), tb = _mm_set1_ps(t);
    for (; X + 4 <= x1; X += 4) { /* 4 pixels: 16 values rounded and packed into one store */
        __m128i q[4];
        for (int k = 0; k < 4; k++)
            q[k] = _mm_cvtps_epi32(_mm_add_ps(_mm_mul_ps(A[X + k], ta), _mm_mul_ps(B[X + k], tb)));
        __m128i v = _mm_packus_epi16(_mm_packs_epi32(q[0], q[1]), _mm_packs_epi32(q[2], q[3]));
        _mm_storeu_si128((__m128i *)(o + 4 * (Py_ssize_t)X), v);
    }
#endif
    for (; X < x1; X++)
        px_store(o + 4 * (Py_ssize_t)X, px_lerp(A[X], B[X], t));
}

/* the bilinear source taps of output index i of n for a source of m samples (pixel centres
 * aligned, border replicate): lo, hi and the weight of hi */
static inline void linear_taps(int i, int n, int m, int *lo, int *hi, float *t)
{
    double u = (i + 0.5) * ((double)m / n) - 0.5;
    int a = (int)floor(u);
    *t = (float)(u - a);
    *lo = a < 0 ? 0 : (a >= m ? m - 1 : a);
    *hi = a + 1 < 0 ? 0 : (a + 1 >= m ? m - 1 : a + 1);
}

static int smooth_pad_c(const uint8_t *photo, int h, int w, const uint8_t *far, int fh, int fw, int p, int f,
                        uint8_t *out)
{
    const int H = h + 2 * p, W = w + 2 * p, nf = (f + 1) * (f + 1);
    /* scratch: `far` as float pixels and scaled to out's width (fh rows of W pixels); the
     * column taps; the fade's weights by (dy, dx) px outside the photo; the band's mirror
     * columns */
    px4 *rows = PyMem_RawMalloc(sizeof(px4) * ((size_t)fh * W + (size_t)fh * fw));
    int *cols = PyMem_RawMalloc(sizeof(int) * (3 * (size_t)W));
    float *ct = PyMem_RawMalloc(sizeof(float) * ((size_t)W + 3 * (size_t)nf));
    if (rows == NULL || cols == NULL || ct == NULL) {
        PyMem_RawFree(rows);
        PyMem_RawFree(cols);
        PyMem_RawFree(ct);
        return -1;
    }
    px4 *farf = rows + (Py_ssize_t)fh * W;
    int *mcol = cols + 2 * W;
    float *fade = ct + W, *wm = fade + nf, *wf = wm + nf;
    for (int dy = 0; dy <= f; dy++)
        for (int dx = 0; dx <= f; dx++) {
            const int i = dy * (f + 1) + dx;
            float a = 1.0f - hypotf((float)dx, (float)dy) / (float)(f > 1 ? f : 1);
            a = a < 0.0f ? 0.0f : (a > 1.0f ? 1.0f : a);
            a = a * a * (3.0f - 2.0f * a);
            /* the blend (m a + q b) / (a + b + 1e-5) of cv2.blendLinear, as two products */
            const float b = 1.0f - a, den = a + b + 1e-5f;
            fade[i] = a;
            wm[i] = a / den;
            wf[i] = b / den;
        }
    for (int X = 0; X < W; X++) {
        linear_taps(X, W, fw, cols + 2 * X, cols + 2 * X + 1, ct + X);
        mcol[X] = reflect101(X - p, w);
    }
    for (Py_ssize_t i = 0; i < (Py_ssize_t)fh * fw; i++)
        farf[i] = px_load3(far + 3 * i);
    for (int r = 0; r < fh; r++) {
        const px4 *src = farf + (Py_ssize_t)r * fw;
        px4 *dst = rows + (Py_ssize_t)r * W;
        for (int X = 0; X < W; X++)
            dst[X] = px_lerp(src[cols[2 * X]], src[cols[2 * X + 1]], ct[X]);
    }
    for (int Y = 0; Y < H; Y++) {
        int ra, rb;
        float t;
        linear_taps(Y, H, fh, &ra, &rb, &t);
        const px4 *A = rows + (Py_ssize_t)ra * W, *B = rows + (Py_ssize_t)rb * W;
        uint8_t *o = out + (Py_ssize_t)Y * W * 4;
        const int y = Y - p, in_row = y >= 0 && y < h;
        if (in_row) { /* the far field left and right of the photo row, and the row */
            far_row(A, B, t, 0, p, o);
            memcpy(o + 4 * (Py_ssize_t)p, photo + (Py_ssize_t)y * w * 4, 4 * (size_t)w);
            far_row(A, B, t, p + w, W, o);
        } else {
            far_row(A, B, t, 0, W, o);
        }
        /* the band of f px around the photo: its mirror fading into the far field */
        const int dy = y < 0 ? -y : (y > h - 1 ? y - (h - 1) : 0);
        if (dy > f)
            continue;
        const uint8_t *mrow = photo + (Py_ssize_t)reflect101(y, h) * w * 4;
        const float *am = wm + dy * (f + 1), *af = wf + dy * (f + 1), *aa = fade + dy * (f + 1);
        for (int X = p - f; X < p + w + f; X++) {
            const int x = X - p;
            if (dy == 0 && x == 0) { /* inside the photo */
                X = p + w - 1;
                continue;
            }
            const int dx = x < 0 ? -x : (x > w - 1 ? x - (w - 1) : 0);
            if (!(aa[dx] > 0.0f))
                continue; /* the far field alone */
            uint8_t *q = o + 4 * X;
            px_store(q, px_mix(px_load4(mrow + 4 * (Py_ssize_t)mcol[X]), am[dx], px_load4(q), af[dx]));
        }
    }
    PyMem_RawFree(rows);
    PyMem_RawFree(cols);
    PyMem_RawFree(ct);
    return 0;
}

PyDoc_STRVAR(smooth_pad_doc,
"smooth_pad(photo, h, w, far, fh, fw, p, f, out) -> None\n\n"
"The ``smooth`` out-of-image fill of facesynth.functional in one pass: out (uint8 (h + 2p, w + 2p, 4),\n"
"BGRA) is the BGRA photo (h, w, 4) at (p, p), its reflect-101 mirror fading over the f px around it\n"
"into `far` (uint8 (fh, fw, 3) BGR, the blurred small copy) scaled bilinearly to out's size, and\n"
"that scaled copy beyond.");

static PyObject *smooth_pad(PyObject *self, PyObject *args)
{
    Py_buffer photo, far, out;
    int h, w, fh, fw, p, f;
    if (!PyArg_ParseTuple(args, "y*iiy*iiiiw*", &photo, &h, &w, &far, &fh, &fw, &p, &f, &out))
        return NULL;
    PyObject *result = NULL;
    if (h < 1 || w < 1 || fh < 1 || fw < 1 || p < 0 || f < 1 || f > p ||
        photo.len != (Py_ssize_t)h * w * 4 || far.len != (Py_ssize_t)fh * fw * 3 ||
        out.len != (Py_ssize_t)(h + 2 * p) * (w + 2 * p) * 4) {
        PyErr_SetString(PyExc_ValueError, "facesynth._kernels.smooth_pad: buffer sizes do not match");
        goto done;
    }
    int r;
    Py_BEGIN_ALLOW_THREADS
    r = smooth_pad_c(photo.buf, h, w, far.buf, fh, fw, p, f, out.buf);
    Py_END_ALLOW_THREADS
    if (r < 0)
        PyErr_NoMemory();
    else {
        Py_INCREF(Py_None);
        result = Py_None;
    }
done:
    PyBuffer_Release(&photo);
    PyBuffer_Release(&far);
    PyBuffer_Release(&out);
    return result;
}

/* d[i] += s[i] */
static void add_u8_into(uint32_t *restrict d, const uint8_t *restrict s, Py_ssize_t n)
{
    for (Py_ssize_t i = 0; i < n; i++)
        d[i] += s[i];
}

PyDoc_STRVAR(shrink_area_doc,
"shrink_area(image, h, w, c, k, out) -> None\n\n"
"out (uint8 (h // k, w // k, c)) = the means of the k x k blocks of the uint8 (h, w, c) image, rounded\n"
"to nearest even: what cv2.resize(INTER_AREA) gives for an integer factor (its fast path).");

static PyObject *shrink_area(PyObject *self, PyObject *args)
{
    Py_buffer img, out;
    int h, w, c, k;
    if (!PyArg_ParseTuple(args, "y*iiiiw*", &img, &h, &w, &c, &k, &out))
        return NULL;
    PyObject *result = NULL;
    if (h < 1 || w < 1 || c < 1 || k < 1 || h < k || w < k || img.len != (Py_ssize_t)h * w * c ||
        out.len != (Py_ssize_t)(h / k) * (w / k) * c) {
        PyErr_SetString(PyExc_ValueError, "facesynth._kernels.shrink_area: buffer sizes do not match");
        goto done;
    }
    const int oh = h / k, ow = w / k, rowlen = ow * k * c;
    uint32_t *acc = PyMem_RawMalloc(sizeof(uint32_t) * (size_t)rowlen);
    if (acc == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    const uint8_t *src = img.buf;
    uint8_t *dst = out.buf;
    const float scale = 1.0f / (float)(k * k);
    for (int i = 0; i < oh; i++) {
        memset(acc, 0, sizeof(uint32_t) * (size_t)rowlen);
        for (int r = 0; r < k; r++) /* the block rows, summed over whole rows (vectorized) */
            add_u8_into(acc, src + ((Py_ssize_t)i * k + r) * w * c, rowlen);
        for (int j = 0; j < ow; j++)
            for (int ch = 0; ch < c; ch++) {
                uint32_t sum = 0;
                for (int q = 0; q < k; q++)
                    sum += acc[(j * k + q) * c + ch];
                int v = round_even((float)sum * scale);
                dst[((Py_ssize_t)i * ow + j) * c + ch] = (uint8_t)(v > 255 ? 255 : v);
            }
    }
    Py_END_ALLOW_THREADS
    PyMem_RawFree(acc);
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&img);
    PyBuffer_Release(&out);
    return result;
}

PyDoc_STRVAR(cubic_doc,
"cubic(U, M, base, H, W, padded, Hp, Wp, pad, start, out, isa=0) -> int\n\n"
"Project float32 points U (planar: n x's, n y's, n z's) with the float64 3x4 matrix M (row-major) and\n"
"write their cubic samples of the BGRA uint8 photo `base` (H x W x 4) to out (n x 3 uint8), from\n"
"point `start` on. Footprints leaving the photo read `padded` (Hp x Wp x 4, the photo padded by\n"
"`pad` px; clamped beyond); when `padded` is None the call stops there. Returns the index of the\n"
"first point not written (n when all are). `isa`: 0 the best this CPU runs, 1 AVX2 + FMA, 2 AVX-512\n"
"(the variants give identical results).");

static PyObject *cubic(PyObject *self, PyObject *args)
{
    Py_buffer U, M, base, out, padded = {0};
    PyObject *padded_obj;
    int H, W, Hp, Wp, pad, isa = 0;
    Py_ssize_t start;
    if (!PyArg_ParseTuple(args, "y*y*y*iiOiiinw*|i", &U, &M, &base, &H, &W, &padded_obj, &Hp, &Wp, &pad, &start, &out,
                          &isa))
        return NULL;
    PyObject *result = NULL;
    int have_padded = padded_obj != Py_None;
    if (have_padded && PyObject_GetBuffer(padded_obj, &padded, PyBUF_C_CONTIGUOUS) < 0)
        goto done;
    Py_ssize_t n = U.len / 12;
    if (!available()) {
        PyErr_SetString(PyExc_RuntimeError, "facesynth._kernels.cubic needs a CPU with AVX2 and FMA");
        goto done;
    }
    if (isa < 0 || isa > isa_level()) {
        PyErr_Format(PyExc_ValueError, "facesynth._kernels.cubic: isa %d is not available on this CPU (best: %d)", isa,
                     isa_level());
        goto done;
    }
    if (isa == 0)
        isa = isa_level();
    if (U.len % 12 || M.len != 12 * (Py_ssize_t)sizeof(double) || out.len != 3 * n || H < 4 || W < 4 ||
        base.len != (Py_ssize_t)H * W * 4 || start < 0 || start > n ||
        (have_padded && (Hp < 1 || Wp < 1 || pad < 0 || padded.len != (Py_ssize_t)Hp * Wp * 4))) {
        PyErr_SetString(PyExc_ValueError, "facesynth._kernels.cubic: buffer sizes do not match the shapes given");
        goto done;
    }
    Py_ssize_t stop;
#if FS_X86
    Py_BEGIN_ALLOW_THREADS
    stop = (isa == 2 ? cubic_avx512 : cubic_avx2)((const float *)U.buf, n, (const double *)M.buf,
                                                   (const uint8_t *)base.buf, H, W,
                                                   have_padded ? (const uint8_t *)padded.buf : NULL, Hp, Wp, pad,
                                                   start, (uint8_t *)out.buf);
    Py_END_ALLOW_THREADS
#else
    stop = 0;
#endif
    result = PyLong_FromSsize_t(stop);
done:
    PyBuffer_Release(&U);
    PyBuffer_Release(&M);
    PyBuffer_Release(&base);
    PyBuffer_Release(&out);
    if (have_padded && padded.obj != NULL)
        PyBuffer_Release(&padded);
    return result;
}

static PyMethodDef methods[] = {
    {"cubic", cubic, METH_VARARGS, cubic_doc},
    {"symmetry_weights", symmetry_weights, METH_VARARGS, symmetry_weights_doc},
    {"mirror_blend", mirror_blend, METH_VARARGS, mirror_blend_doc},
    {"black_border_mask", black_border_mask, METH_VARARGS, black_border_mask_doc},
    {"smooth_pad", smooth_pad, METH_VARARGS, smooth_pad_doc},
    {"shrink_area", shrink_area, METH_VARARGS, shrink_area_doc},
    {"refine_pose", refine_pose, METH_VARARGS, refine_pose_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "facesynth._kernels",
    "Fused project-and-sample cubic render kernel (AVX2 + FMA); see facesynth.functional.", -1, methods,
};

PyMODINIT_FUNC PyInit__kernels(void)
{
    PyObject *mod = PyModule_Create(&module);
    if (mod != NULL && (PyModule_AddIntConstant(mod, "AVAILABLE", available()) < 0 ||
                        PyModule_AddIntConstant(mod, "ISA_LEVEL", isa_level()) < 0)) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
