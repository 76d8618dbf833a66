/* The fused project-and-sample kernel of the render (facesynth.render.warp.sample_cubic; paper
 * Eq. 1-2), for x86-64 with AVX2 + FMA and an AVX-512 variant chosen at run time. For each 3D
 * point of a table: project it with the 3x4 camera matrix M, sample the photo there with cubic
 * convolution (Keys, a = -0.75, as OpenCV's INTER_CUBIC) and round to uint8, in one pass. The
 * points come planar (all x, all y, all z: plain vector loads); the projection and the cubic
 * weights run 8 points at a time; each sample reads its 4x4 footprint as 4 rows of 16 bytes from
 * a BGRA uint8 image, where cv2.remap's cubic path is scalar. Results match OpenCV to within one
 * grey level (OpenCV quantizes the sample position to 1/32 px, this kernel does not).
 *
 * Samples whose footprint lies inside `base` (the photo) read it; the others read `padded` (the
 * photo with its out-of-image fill, `pad` px each side), with the same 16-byte row loads while
 * the footprint lies inside it and each tap clamped beyond it (border replicate). Without
 * `padded`, the kernel stops at the first point that needs it and returns its index, so the
 * caller builds the padded copy only when a view needs it and resumes there.
 *
 * On a CPU without AVX2/FMA the module's AVAILABLE is 0 and facesynth samples with OpenCV.
 */
#include "kernels.h"

#if FS_X86
/* Point i's BGRA sums r4 written to out as its 3 bytes (in the kernel body below): at pixel i, or
 * at pixel at[i] when the caller scatters into a whole view; with `mix`, blended with what that
 * pixel holds (keep = mix[i], take = mix[n + i]: keep * pixel + take * sample) */
#define FS_STORE_POINT(r4, i)                                                                            \
    {                                                                                                    \
        uint8_t *o = out + 3 * (at != NULL ? at[i] : (i));                                               \
        if (mix != NULL)                                                                                 \
            r4 = _mm_fmadd_ps(_mm_set1_ps(mix[n + (i)]), r4,                                             \
                              _mm_mul_ps(_mm_set1_ps(mix[i]), _mm_setr_ps(o[0], o[1], o[2], 0.0f)));     \
        __m128i q = _mm_cvtps_epi32(r4); /* round to nearest even, then saturate to 0..255 */            \
        q = _mm_packus_epi16(_mm_packs_epi32(q, q), q);                                                  \
        uint32_t b4 = (uint32_t)_mm_cvtsi128_si32(q);                                                    \
        if (at == NULL && mix == NULL && (i) + 1 < n) { /* one 4-byte store: its 4th byte is the next point's */ \
            memcpy(o, &b4, 4);                                                                           \
        } else {                                                                                         \
            o[0] = (uint8_t)b4;                                                                          \
            o[1] = (uint8_t)(b4 >> 8);                                                                   \
            o[2] = (uint8_t)(b4 >> 16);                                                                  \
        }                                                                                                \
    }

/* The kernel body, shared by the ISA variants below. They differ only in how a footprint's four
 * 16-byte rows (4 taps x BGRA) are weighted and summed: ZERO declares the accumulator, ROW(px, w)
 * adds row px (an __m128i) times its vertical weight w, SUM(r4, k) weights the four taps of
 * point k horizontally and leaves the BGRA sums in the __m128 r4. */
#define FS_DEFINE_CUBIC(NAME, TARGET, ZERO, ROW, SUM)                                                   \
__attribute__((target(TARGET)))                                                                          \
static Py_ssize_t NAME(const float *U, Py_ssize_t n, const double *Md, const uint8_t *base, int H, int W, \
                       const uint8_t *padded, int Hp, int Wp, int pad, Py_ssize_t start, uint8_t *out,    \
                       const int64_t *at, const float *mix)                                               \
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
                FS_STORE_POINT(r4, i0 + k)                                                               \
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
            FS_STORE_POINT(r4, i0 + k)                                                                   \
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

const char cubic_doc[] = PyDoc_STR(
"cubic(U, M, base, H, W, padded, Hp, Wp, pad, start, out, isa=0, at=None, mix=None) -> int\n\n"
"Project float32 points U (planar: n x's, n y's, n z's) with the float64 3x4 matrix M (row-major) and\n"
"write their cubic samples of the BGRA uint8 photo `base` (H x W x 4) to out (n x 3 uint8), from\n"
"point `start` on. Footprints leaving the photo read `padded` (Hp x Wp x 4, the photo padded by\n"
"`pad` px; clamped beyond); when `padded` is None the call stops there. Returns the index of the\n"
"first point not written (n when all are). `isa`: 0 the best this CPU runs, 1 AVX2 + FMA, 2 AVX-512\n"
"(the variants give identical results). `at`: None, or int64 (n,) the pixel of out (m x 3 uint8,\n"
"every at[i] in 0..m-1) each point's sample goes to (the rest of out is left as it is). `mix`: None,\n"
"or float32 (2, n) (keep, take): each point's pixel becomes keep * pixel + take * sample, rounded.");

PyObject *cubic(PyObject *self, PyObject *args)
{
    Py_buffer U, M, base, out, padded = {0}, at = {0}, mix = {0};
    PyObject *padded_obj, *at_obj = Py_None, *mix_obj = Py_None;
    int H, W, Hp, Wp, pad, isa = 0;
    Py_ssize_t start;
    if (!PyArg_ParseTuple(args, "y*y*y*iiOiiinw*|iOO", &U, &M, &base, &H, &W, &padded_obj, &Hp, &Wp, &pad, &start,
                          &out, &isa, &at_obj, &mix_obj))
        return NULL;
    PyObject *result = NULL;
    int have_padded = padded_obj != Py_None;
    if (have_padded && PyObject_GetBuffer(padded_obj, &padded, PyBUF_C_CONTIGUOUS) < 0)
        goto done;
    int have_at = at_obj != Py_None;
    if (have_at && PyObject_GetBuffer(at_obj, &at, PyBUF_C_CONTIGUOUS) < 0)
        goto done;
    int have_mix = mix_obj != Py_None;
    if (have_mix && PyObject_GetBuffer(mix_obj, &mix, PyBUF_C_CONTIGUOUS) < 0)
        goto done;
    Py_ssize_t n = U.len / 12;
    if (!available()) {
        PyErr_SetString(PyExc_RuntimeError, "facesynth.render._kernels.cubic needs a CPU with AVX2 and FMA");
        goto done;
    }
    if (isa < 0 || isa > isa_level()) {
        PyErr_Format(PyExc_ValueError,
                     "facesynth.render._kernels.cubic: isa %d is not available on this CPU (best: %d)", isa,
                     isa_level());
        goto done;
    }
    if (isa == 0)
        isa = isa_level();
    if (U.len % 12 || M.len != 12 * (Py_ssize_t)sizeof(double) || (have_at ? out.len % 3 || at.len != 8 * n :
                                                                   out.len != 3 * n) || H < 4 || W < 4 ||
        (have_mix && mix.len != 8 * n) ||
        base.len != (Py_ssize_t)H * W * 4 || start < 0 || start > n ||
        (have_padded && (Hp < 1 || Wp < 1 || pad < 0 || padded.len != (Py_ssize_t)Hp * Wp * 4))) {
        PyErr_SetString(PyExc_ValueError,
                        "facesynth.render._kernels.cubic: buffer sizes do not match the shapes given");
        goto done;
    }
    if (have_at) { /* every pixel inside out: a bad index is an error, never a stray write */
        const int64_t *a = (const int64_t *)at.buf;
        Py_ssize_t m = out.len / 3;
        for (Py_ssize_t i = 0; i < n; i++)
            if (a[i] < 0 || a[i] >= m) {
                PyErr_Format(PyExc_IndexError, "facesynth.render._kernels.cubic: at[%zd] = %lld is outside out's %zd pixels",
                             i, (long long)a[i], m);
                goto done;
            }
    }
    Py_ssize_t stop;
#if FS_X86
    Py_BEGIN_ALLOW_THREADS
    stop = (isa == 2 ? cubic_avx512 : cubic_avx2)((const float *)U.buf, n, (const double *)M.buf,
                                                   (const uint8_t *)base.buf, H, W,
                                                   have_padded ? (const uint8_t *)padded.buf : NULL, Hp, Wp, pad,
                                                   start, (uint8_t *)out.buf,
                                                   have_at ? (const int64_t *)at.buf : NULL,
                                                   have_mix ? (const float *)mix.buf : NULL);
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
    if (at.obj != NULL)
        PyBuffer_Release(&at);
    if (mix.obj != NULL)
        PyBuffer_Release(&mix);
    return result;
}

int fs_sampling_isa(void) { return isa_level(); }
