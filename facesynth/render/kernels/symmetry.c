/* Soft symmetry (facesynth.render.symmetry: symmetry_weights and soft_symmetry's blend), plain C
 * (any CPU): numpy needs some 25 passes over the points for the weights, OpenCV a remap and a
 * uint8 blend for the mirror; here each is one pass.
 */
#include "kernels.h"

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

const char symmetry_weights_doc[] = PyDoc_STR(
"symmetry_weights(P, n, PP, nP, keep, cx, cy, cz, lo, hi, dp, dm, tol, out) -> None\n\n"
"The mirror weight of each of N points (facesynth.render.symmetry.symmetry_weights): P, n float32\n"
"(N, 3) points and normals (mm), PP = |P|^2, nP = n.P, keep float32 (N,); (cx, cy, cz) the camera\n"
"centre; lo, hi the facing ramp; dp, dm float32 (N,) depth behind the occluders of each point and its\n"
"mirror (None: no occlusion test) with ramp tol..2 tol. Writes float32 (N,) out.");

PyObject *symmetry_weights(PyObject *self, PyObject *args)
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
        PyErr_SetString(PyExc_ValueError, "facesynth.render._kernels.symmetry_weights: buffer sizes do not match");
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

const char mirror_blend_doc[] = PyDoc_STR(
"mirror_blend(view, H, W, y0, y1, x0, x1, wmap, keep_map, mirror_xy) -> None\n\n"
"In place on uint8 (H, W, 3) view, over rows y0..y1 and columns x0..x1: each pixel with weight\n"
"w = wmap * keep_map > 0 becomes (1 - w) view + w view[mirror] (rounded), mirror = the nearest pixel\n"
"to mirror_xy (float32 (H, W, 2); outside the view reads black), as cv2.remap(INTER_NEAREST) +\n"
"cv2.blendLinear do. wmap: float32 (y1 - y0, x1 - x0); keep_map: float32 (H, W).");

PyObject *mirror_blend(PyObject *self, PyObject *args)
{
    Py_buffer view, wmap, keep, mir;
    int H, W, y0, y1, x0, x1;
    if (!PyArg_ParseTuple(args, "w*iiiiiiy*y*y*", &view, &H, &W, &y0, &y1, &x0, &x1, &wmap, &keep, &mir))
        return NULL;
    PyObject *result = NULL;
    if (H < 1 || W < 1 || view.len != (Py_ssize_t)H * W * 3 || y0 < 0 || y1 > H || y0 > y1 || x0 < 0 || x1 > W ||
        x0 > x1 || wmap.len != (Py_ssize_t)(y1 - y0) * (x1 - x0) * 4 || keep.len != (Py_ssize_t)H * W * 4 ||
        mir.len != (Py_ssize_t)H * W * 8) {
        PyErr_SetString(PyExc_ValueError, "facesynth.render._kernels.mirror_blend: buffer sizes do not match");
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
