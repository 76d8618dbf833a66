/* The crown's layout (facesynth.render.hair_reach), plain C (any CPU): each crown pixel's point
 * moved along its ray for the photo's reach in one pass (the numpy path: ~12 passes over the
 * crown's pixels, most of a turned view's retouch time).
 */
#include "kernels.h"

const char crown_move_doc[] = PyDoc_STR(
"crown_move(planar, stride, limit, fraction, inner, ray0, ray1, ray_w, out_way, in_way, reach, idx, moved) -> k\n\n"
"Moves the points of the n crown pixels (columns 0..n of float32 planar (3, stride), in place)\n"
"for the photo's reach per ray (float32 reach (R,)): each one's reach interpolated between its\n"
"rays (int64 ray0, ray1, float32 ray_w (n,)), its place along its ray laid out as\n"
"hair_reach.crown_layout (float32 fraction, inner (n,)) and its point moved by (out - 1) * out_way\n"
"+ inside * in_way (float32 (3, n)). Of columns 0..limit only the k that move are kept: packed to\n"
"the front in order, their int64 pixel indices (of idx) written to moved (k,); columns from limit\n"
"on are moved in place.");

PyObject *crown_move(PyObject *self, PyObject *args)
{
    Py_buffer P, F, I, R0, R1, RW, OW, IW, RE, X, XO;
    Py_ssize_t stride, limit, k = 0;
    if (!PyArg_ParseTuple(args, "w*nny*y*y*y*y*y*y*y*y*w*", &P, &stride, &limit, &F, &I, &R0, &R1, &RW, &OW, &IW,
                          &RE, &X, &XO))
        return NULL;
    PyObject *result = NULL;
    Py_ssize_t n = F.len / 4, nr = RE.len / 4;
    if (F.len % 4 || I.len != F.len || R0.len != 8 * n || R1.len != 8 * n || RW.len != F.len ||
        OW.len != 3 * F.len || IW.len != 3 * F.len || RE.len % 4 || nr < 1 || stride < n || P.len != 12 * stride ||
        limit < 0 || limit > n || X.len < 8 * n || XO.len < 8 * limit) {
        PyErr_SetString(PyExc_ValueError, "facesynth.render._kernels.crown_move: buffer sizes do not match");
        goto done;
    }
    {
        float *p = P.buf;
        const float *f = F.buf, *in = I.buf, *w = RW.buf, *ow = OW.buf, *iw = IW.buf, *reach = RE.buf;
        const int64_t *r0 = R0.buf, *r1 = R1.buf, *idx = X.buf;
        int64_t *moved = XO.buf;
        for (Py_ssize_t i = 0; i < n; i++) {
            if (r0[i] < 0 || r1[i] < 0 || r0[i] >= nr || r1[i] >= nr) {
                PyErr_SetString(PyExc_IndexError, "facesynth.render._kernels.crown_move: ray out of range");
                goto done;
            }
        }
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++) {
            float a = reach[r0[i]] + w[i] * (reach[r1[i]] - reach[r0[i]]);
            float fi = f[i], m = in[i];
            if (fi <= a)
                continue; /* within the reach: the point stays (and before limit, is dropped) */
            float span = a + m, period = span + span, ph = fi - a;
            if (ph >= period)
                ph = ph - period * floorf(ph / period);
            float u = fabsf(ph - span) - m;
            float out = (u > 0.0f ? u : 0.0f) / fi - 1.0f, inside = (u < 0.0f ? -u : 0.0f) / m;
            Py_ssize_t to = i;
            if (i < limit) { /* packed in order: to <= i, so nothing not yet read is overwritten */
                to = k++;
                moved[to] = idx[i];
            }
            for (int c = 0; c < 3; c++)
                p[c * stride + to] = p[c * stride + i] + out * ow[c * n + i] + inside * iw[c * n + i];
        }
        Py_END_ALLOW_THREADS
    }
    result = PyLong_FromSsize_t(k);
done:
    PyBuffer_Release(&P);
    PyBuffer_Release(&F);
    PyBuffer_Release(&I);
    PyBuffer_Release(&R0);
    PyBuffer_Release(&R1);
    PyBuffer_Release(&RW);
    PyBuffer_Release(&OW);
    PyBuffer_Release(&IW);
    PyBuffer_Release(&RE);
    PyBuffer_Release(&X);
    PyBuffer_Release(&XO);
    return result;
}
