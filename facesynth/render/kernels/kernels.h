/* Shared by the C sources of facesynth's optional extension facesynth.render._kernels (one source
 * per kernel: sampling.c, pose.c, symmetry.c, border_mask.c, smooth_pad.c, occlusion.c, reach.c, rows.c; module.c registers
 * them): the includes, the x86 switch, rounding and the 4-lane BGRA pixel helpers that
 * symmetry.c and smooth_pad.c both use (static inline: each source compiles its own copy), and
 * the entry points each source defines.
 */
#ifndef FACESYNTH_KERNELS_H
#define FACESYNTH_KERNELS_H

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

/* The Python entry points and their doc strings (module.c registers them), by source */
#define FS_ENTRY(name)                              \
    PyObject *name(PyObject *self, PyObject *args); \
    extern const char name##_doc[];
FS_ENTRY(cubic)                                   /* sampling.c */
FS_ENTRY(refine_pose)                             /* pose.c */
FS_ENTRY(symmetry_weights) FS_ENTRY(mirror_blend) /* symmetry.c */
FS_ENTRY(black_border_mask)                       /* border_mask.c */
FS_ENTRY(smooth_pad) FS_ENTRY(shrink_area)        /* smooth_pad.c */
FS_ENTRY(depth_splat) FS_ENTRY(reflect_offsets) FS_ENTRY(occlusion_lookup) /* occlusion.c */
FS_ENTRY(crown_move)                              /* reach.c */
FS_ENTRY(row_smooth)                              /* rows.c */
/* the best sampler variant this CPU runs: 2 AVX-512, 1 AVX2 + FMA, 0 none (sampling.c) */
int fs_sampling_isa(void);

#endif
