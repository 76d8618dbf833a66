/* Input preparation, part 2 (facesynth.render.source), plain C (any CPU): the ``extend`` and
 * ``smooth`` out-of-image fills written straight as the BGRA padded copy the fused sampler reads, and the
 * 1/8 block means (cv2.INTER_AREA for an integer factor) that fill and the black-border fill
 * start from.
 */
#include "kernels.h"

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

/* OpenCV's borderInterpolate for BORDER_REPLICATE */
static inline int clamp_index(int i, int n)
{
    return i < 0 ? 0 : (i >= n ? n - 1 : i);
}

/* the band's source index: the mirror (smooth) or the border pixel carried out (extend) */
static inline int band_index(int i, int n, int mirror)
{
    return mirror ? reflect101(i, n) : clamp_index(i, n);
}

/* the index in the border loop (clockwise from the top-left corner, 2 (h + w) - 4 pixels) of the
 * border pixel (yc, xc) */
static inline Py_ssize_t loop_index(int yc, int xc, int h, int w)
{
    if (yc == 0)
        return xc;
    if (xc == w - 1)
        return (Py_ssize_t)(w - 1) + yc;
    if (yc == h - 1)
        return (Py_ssize_t)(w - 1) + (h - 1) + (w - 1 - xc);
    return 2 * (Py_ssize_t)(w - 1) + (h - 1) + (h - 1 - yc);
}

/* smoothstep from 1 at 0 to 0 at `end` (> 0) */
static inline float fall(float d, float end)
{
    float a = 1.0f - d / end;
    a = a < 0.0f ? 0.0f : (a > 1.0f ? 1.0f : a);
    return a * a * (3.0f - 2.0f * a);
}

static int smooth_pad_c(const uint8_t *photo, const uint8_t *loop, int h, int w, const uint8_t *far, int fh, int fw,
                        int p, int f, int mirror, int raw, uint8_t *out)
{
    const int H = h + 2 * p, W = w + 2 * p, nf = (f + 1) * (f + 1);
    /* extend: the raw border gives way to the smoothed one (`loop`) over the first `raw` px */
    const float raw_end = (float)(raw > 1 ? raw : 1);
    /* scratch: `far` as float pixels and scaled to out's width (fh rows of W pixels); the
     * column taps; the fade's weights by (dy, dx) px outside the photo; the band's mirror
     * columns */
    const Py_ssize_t nloop = loop != NULL ? 2 * ((Py_ssize_t)h + w) - 4 : 0;
    px4 *rows = PyMem_RawMalloc(sizeof(px4) * ((size_t)fh * W + (size_t)fh * fw + (size_t)nloop));
    int *cols = PyMem_RawMalloc(sizeof(int) * (5 * (size_t)W));
    float *ct = PyMem_RawMalloc(sizeof(float) * ((size_t)W + 4 * (size_t)nf));
    if (rows == NULL || cols == NULL || ct == NULL) {
        PyMem_RawFree(rows);
        PyMem_RawFree(cols);
        PyMem_RawFree(ct);
        return -1;
    }
    px4 *farf = rows + (Py_ssize_t)fh * W, *loopf = farf + (Py_ssize_t)fh * fw;
    int *mcol = cols + 2 * W, *ltop = cols + 3 * W, *lbot = cols + 4 * W;
    float *fade = ct + W, *wm = fade + nf, *wf = wm + nf, *wr = wf + nf;
    for (int dy = 0; dy <= f; dy++)
        for (int dx = 0; dx <= f; dx++) {
            const int i = dy * (f + 1) + dx;
            const float d = hypotf((float)dx, (float)dy);
            const float a = fall(d, (float)(f > 1 ? f : 1));
            wr[i] = mirror || loop == NULL ? 1.0f : fall(d, raw_end);
            /* the blend (m a + q b) / (a + b + 1e-5) of cv2.blendLinear, as two products */
            const float b = 1.0f - a, den = a + b + 1e-5f;
            fade[i] = a;
            wm[i] = a / den;
            wf[i] = b / den;
        }
    for (int X = 0; X < W; X++) {
        linear_taps(X, W, fw, cols + 2 * X, cols + 2 * X + 1, ct + X);
        mcol[X] = band_index(X - p, w, mirror);
        ltop[X] = (int)loop_index(0, mcol[X], h, w);     /* extend: the loop index of the top and */
        lbot[X] = (int)loop_index(h - 1, mcol[X], h, w); /* bottom border pixels above / below X */
    }
    for (Py_ssize_t i = 0; i < nloop; i++)
        loopf[i] = px_load4(loop + 4 * i);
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
        const int yc = band_index(y, h, mirror);
        const uint8_t *mrow = photo + (Py_ssize_t)yc * w * 4;
        const float *am = wm + dy * (f + 1), *af = wf + dy * (f + 1), *aa = fade + dy * (f + 1),
                    *ar = wr + dy * (f + 1);
        /* extend: the loop indexes of this row's border pixels (top / bottom rows: per column) */
        const int *lrow = yc == 0 ? ltop : (yc == h - 1 ? lbot : NULL);
        const int il = (int)loop_index(yc, 0, h, w), ir = (int)loop_index(yc, w - 1, h, w);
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
            px4 e;
            if (ar[dx] >= 1.0f) /* smooth: the mirror */
                e = px_load4(mrow + 4 * (Py_ssize_t)mcol[X]);
            else { /* extend: the border pixel giving way to the smoothed border */
                e = loopf[lrow != NULL ? lrow[X] : (x < 0 ? il : ir)];
                if (ar[dx] > 0.0f)
                    e = px_lerp(e, px_load4(mrow + 4 * (Py_ssize_t)mcol[X]), ar[dx]);
            }
            px_store(q, px_mix(e, am[dx], px_load4(q), af[dx]));
        }
    }
    PyMem_RawFree(rows);
    PyMem_RawFree(cols);
    PyMem_RawFree(ct);
    return 0;
}

const char smooth_pad_doc[] = PyDoc_STR(
"smooth_pad(photo, loop, h, w, far, fh, fw, p, f, mirror, raw, out) -> None\n\n"
"The ``extend`` / ``smooth`` out-of-image fill of facesynth.render.source in one pass: out (uint8\n"
"(h + 2p, w + 2p, 4), BGRA) is the BGRA photo (h, w, 4) at (p, p), its reflect-101 mirror (mirror 1)\n"
"or its border pixels carried out (mirror 0; giving way over the first `raw` px to those of `loop`,\n"
"uint8 (2 (h + w) - 4, 4): the border smoothed along it, clockwise from the top-left corner, or empty:\n"
"the raw border alone) fading over the f px around it into `far` (uint8 (fh, fw, 3) BGR, the blurred small copy) scaled bilinearly to\n"
"out's size, and that scaled copy beyond.");

PyObject *smooth_pad(PyObject *self, PyObject *args)
{
    Py_buffer photo, loop, far, out;
    int h, w, fh, fw, p, f, mirror, raw;
    if (!PyArg_ParseTuple(args, "y*y*iiy*iiiiiiw*", &photo, &loop, &h, &w, &far, &fh, &fw, &p, &f, &mirror, &raw, &out))
        return NULL;
    PyObject *result = NULL;
    if (h < 1 || w < 1 || fh < 1 || fw < 1 || p < 0 || f < 1 || f > p ||
        photo.len != (Py_ssize_t)h * w * 4 || (!mirror && loop.len != 0 && (h < 2 || w < 2 ||
        loop.len != (2 * ((Py_ssize_t)h + w) - 4) * 4)) || far.len != (Py_ssize_t)fh * fw * 3 ||
        out.len != (Py_ssize_t)(h + 2 * p) * (w + 2 * p) * 4) {
        PyErr_SetString(PyExc_ValueError, "facesynth.render._kernels.smooth_pad: buffer sizes do not match");
        goto done;
    }
    int r;
    Py_BEGIN_ALLOW_THREADS
    r = smooth_pad_c(photo.buf, mirror || loop.len == 0 ? NULL : loop.buf, h, w, far.buf, fh, fw, p, f, mirror, raw,
                     out.buf);
    Py_END_ALLOW_THREADS
    if (r < 0)
        PyErr_NoMemory();
    else {
        Py_INCREF(Py_None);
        result = Py_None;
    }
done:
    PyBuffer_Release(&photo);
    PyBuffer_Release(&loop);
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

const char shrink_area_doc[] = PyDoc_STR("shrink_area(image, h, w, c, k, out) -> None\n\n"
                                         "out (uint8 (h // k, w // k, c)) = the means of the k x k blocks of the "
                                         "uint8 (h, w, c) image, rounded to nearest even: what "
                                         "cv2.resize(INTER_AREA) gives for an integer factor (its fast path).");

PyObject *shrink_area(PyObject *self, PyObject *args)
{
    Py_buffer img, out;
    int h, w, c, k;
    if (!PyArg_ParseTuple(args, "y*iiiiw*", &img, &h, &w, &c, &k, &out))
        return NULL;
    PyObject *result = NULL;
    if (h < 1 || w < 1 || c < 1 || k < 1 || h < k || w < k || img.len != (Py_ssize_t)h * w * c ||
        out.len != (Py_ssize_t)(h / k) * (w / k) * c) {
        PyErr_SetString(PyExc_ValueError, "facesynth.render._kernels.shrink_area: buffer sizes do not match");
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
