/* Stretched rows (facesynth.render.destreak.smooth_stretched_rows_inplace), plain C (any CPU): the
 * revealed cheek's face pixels that the photo shows stretched along the row, smoothed across the
 * rows among face pixels, in one pass (the numpy path: ~15 passes and two gathers).
 */
#include "kernels.h"

const char row_smooth_doc[] = PyDoc_STR(
"row_smooth(view, H, W, points, M, rows, cols, face, taps, threshold, weights, box) -> k\n\n"
"For the n candidate pixels (int32 rows, cols (n,) into the uint8 (H, W, 3) view, written in place,\n"
"in row-major order): float32 points (3n, 3) their points, the points ROW_STEP px along the row, the\n"
"points ROW_STEP rows below; float64 M (3, 4) the input camera. A pixel's stretch is the photo\n"
"distance down the column over that along the row; its weight smoothstep(threshold, 2 threshold,\n"
"stretch) (float32 weights (n,), written). A pixel with weight takes (1 - w) of its colour and w\n"
"of the Gaussian across the rows (float32 taps (2R + 1,)) of the face pixels (uint8 face (H, W),\n"
"1 on the face) in its column as sampled, normalised by their taps' sum (float32 box: room for\n"
"4 floats a pixel of the rows and columns the pixels with weight span, R rows more each side).\n"
"Returns k, the pixels changed.");

PyObject *row_smooth(PyObject *self, PyObject *args)
{
    Py_buffer V, P, Mb, X, XC, F, T, WB, B;
    Py_ssize_t H, W, k = 0;
    float threshold;
    if (!PyArg_ParseTuple(args, "w*nny*y*y*y*y*y*fw*w*", &V, &H, &W, &P, &Mb, &X, &XC, &F, &T, &threshold, &WB,
                          &B))
        return NULL;
    PyObject *result = NULL;
    Py_ssize_t n = X.len / 4, nt = T.len / 4, R = nt / 2;
    if (X.len % 4 || XC.len != X.len || V.len != H * W * 3 || P.len != 36 * n || Mb.len != 96 || F.len != H * W || T.len % 4 ||
        nt % 2 != 1 || WB.len < 4 * n || !(threshold > 0.0f)) {
        PyErr_SetString(PyExc_ValueError, "facesynth.render._kernels.row_smooth: buffer sizes do not match");
        goto done;
    }
    {
        const int32_t *ry = X.buf, *cx = XC.buf;
        for (Py_ssize_t i = 0; i < n; i++) {
            if (ry[i] < 0 || ry[i] >= H || cx[i] < 0 || cx[i] >= W ||
                (i > 0 && (ry[i] < ry[i - 1] || (ry[i] == ry[i - 1] && cx[i] <= cx[i - 1])))) {
                PyErr_SetString(PyExc_IndexError,
                                "facesynth.render._kernels.row_smooth: pixels out of range or out of order");
                goto done;
            }
        }
        uint8_t *view = V.buf;
        const float *p = P.buf, *taps = T.buf;
        const double *m = Mb.buf;
        const uint8_t *face = F.buf;
        float *restrict wt = WB.buf, *box = B.buf;
        const float lo = threshold, inv_span = 1.0f / threshold;
        const float m0 = (float)m[0], m1 = (float)m[1], m2 = (float)m[2], m3 = (float)m[3];
        const float m4 = (float)m[4], m5 = (float)m[5], m6 = (float)m[6], m7 = (float)m[7];
        const float m8 = (float)m[8], m9 = (float)m[9], m10 = (float)m[10], m11 = (float)m[11];
        /* planar: x of the n points, the n along the row, the n below; then y; then z */
        const float *restrict px = p, *restrict py = p + 3 * n, *restrict pz = p + 6 * n;
        Py_ssize_t y0 = H, y1 = -1, x0 = W, x1 = -1, on = 0;
        int too_small = 0;
        Py_BEGIN_ALLOW_THREADS
        /* pass 1: the weights (one branch-free loop over the candidates' three points: vectorised) */
        for (Py_ssize_t i = 0; i < n; i++) {
            float ax = px[i], ay = py[i], az = pz[i], bx = px[n + i], by = py[n + i], bz = pz[n + i];
            float cx_ = px[2 * n + i], cy = py[2 * n + i], cz = pz[2 * n + i];
            /* x_b - x_a = (X_b Z_a - X_a Z_b) / (Z_a Z_b), y_c - y_a likewise: their ratio in one division */
            float za = m8 * ax + m9 * ay + m10 * az + m11, zb = m8 * bx + m9 * by + m10 * bz + m11;
            float zc = m8 * cx_ + m9 * cy + m10 * cz + m11;
            float xa = m0 * ax + m1 * ay + m2 * az + m3, ya = m4 * ax + m5 * ay + m6 * az + m7;
            float xb = m0 * bx + m1 * by + m2 * bz + m3, yc = m4 * cx_ + m5 * cy + m6 * cz + m7;
            float along = fabsf(xb * za - xa * zb) * zc, down = fabsf(yc * za - ya * zc) * zb;
            float floor_ = 1e-4f * fabsf(za * zb * zc); /* (no fmaxf / fminf: libm calls, no vectorising) */
            float t = (down / (along > floor_ ? along : floor_) - lo) * inv_span;
            t = t < 0.0f ? 0.0f : (t > 1.0f ? 1.0f : t);
            wt[i] = t * t * (3.0f - 2.0f * t);
        }
        for (Py_ssize_t i = 0; i < n; i++) {
            if (wt[i] <= 1.0f / 512.0f)
                continue;
            Py_ssize_t y = ry[i], x = cx[i];
            y0 = y < y0 ? y : y0, y1 = y > y1 ? y : y1, x0 = x < x0 ? x : x0, x1 = x > x1 ? x : x1;
            on++;
        }
        if (on > 0) {
            /* the face's colours (and a 1) of the rows the smoothing reads, as floats: 4 a pixel */
            Py_ssize_t r0 = y0 - R < 0 ? 0 : y0 - R, r1 = y1 + R >= H ? H - 1 : y1 + R, w = x1 - x0 + 1;
            if (B.len < (Py_ssize_t)sizeof(float) * 4 * w * (r1 - r0 + 1 + 1)) {
                too_small = 1;
            } else {
                float *restrict acc = box + 4 * w * (r1 - r0 + 1); /* one row of sums after the rows read */
                for (Py_ssize_t r = r0; r <= r1; r++) {
                    float *dst = box + 4 * w * (r - r0);
                    const uint8_t *src = view + 3 * (r * W + x0), *f = face + r * W + x0;
                    for (Py_ssize_t x = 0; x < w; x++) {
                        float g = (float)f[x]; /* 0 or 1 */
                        dst[4 * x] = g * src[3 * x], dst[4 * x + 1] = g * src[3 * x + 1];
                        dst[4 * x + 2] = g * src[3 * x + 2], dst[4 * x + 3] = g;
                    }
                }
                /* pass 2, row by row: the Gaussian across the rows of the row's span, then its pixels
                 * with weight blended (the sums read the copy above: the writes never feed them) */
                Py_ssize_t i = 0;
                while (i < n) {
                    Py_ssize_t y = ry[i], j = i, lo_x = W, hi_x = -1;
                    for (; j < n && ry[j] == y; j++) {
                        if (wt[j] > 1.0f / 512.0f) {
                            Py_ssize_t x = cx[j];
                            lo_x = x < lo_x ? x : lo_x, hi_x = x > hi_x ? x : hi_x;
                        }
                    }
                    if (hi_x >= 0) {
                        Py_ssize_t a0 = 4 * (lo_x - x0), a1 = 4 * (hi_x - x0 + 1);
                        memset(acc + a0, 0, sizeof(float) * (a1 - a0));
                        for (Py_ssize_t d = -R; d <= R; d++) {
                            Py_ssize_t r = y + d;
                            if (r < r0 || r > r1)
                                continue;
                            const float g = taps[d + R], *restrict row = box + 4 * w * (r - r0);
                            for (Py_ssize_t q = a0; q < a1; q++)
                                acc[q] += g * row[q];
                        }
                        for (Py_ssize_t q = i; q < j; q++) {
                            float wq = wt[q];
                            if (wq <= 1.0f / 512.0f)
                                continue;
                            const float *s = acc + 4 * (cx[q] - x0);
                            if (s[3] <= 0.0f)
                                continue;
                            uint8_t *c = view + 3 * (y * W + cx[q]);
                            float inv = wq / s[3];
                            for (int ch = 0; ch < 3; ch++) {
                                int v = round_even(c[ch] + (s[ch] * inv - wq * c[ch]));
                                c[ch] = (uint8_t)(v < 0 ? 0 : (v > 255 ? 255 : v));
                            }
                            k++;
                        }
                    }
                    i = j;
                }
            }
        }
        Py_END_ALLOW_THREADS
        if (too_small) {
            PyErr_SetString(PyExc_ValueError, "facesynth.render._kernels.row_smooth: box buffer too small");
            goto done;
        }
    }
    result = PyLong_FromSsize_t(k);
done:
    PyBuffer_Release(&V);
    PyBuffer_Release(&P);
    PyBuffer_Release(&Mb);
    PyBuffer_Release(&X);
    PyBuffer_Release(&XC);
    PyBuffer_Release(&F);
    PyBuffer_Release(&T);
    PyBuffer_Release(&WB);
    PyBuffer_Release(&B);
    return result;
}
