/* What the photo's camera cannot see behind the head (facesynth.render.occlusion), plain C (any
 * CPU): the occluders' depth splat (np.minimum.at), the nearest trusted cell of every hidden cell
 * of the depth grid with its reflection offset (a distance transform with labels and ~10 numpy
 * passes), and the per-pixel lookup of a view's background points in that grid (a projection,
 * two remaps and ~8 numpy passes over every background pixel), each one pass.
 */
#include "kernels.h"

const char depth_splat_doc[] = PyDoc_STR(
"depth_splat(points, M, g, zb) -> None\n\n"
"The nearest depth per cell: float32 (m, 3) points projected with the float64 (3, 4) M into cell\n"
"coordinates (x / z, y / z truncated to int, as numpy's astype(int32)); each point inside the\n"
"g x g grid lowers float32 zb (g * g, filled with +inf by the caller) at its cell to its depth z.");

PyObject *depth_splat(PyObject *self, PyObject *args)
{
    Py_buffer P, Mb, zb;
    int g;
    if (!PyArg_ParseTuple(args, "y*y*iw*", &P, &Mb, &g, &zb))
        return NULL;
    PyObject *result = NULL;
    if (P.len % 12 || Mb.len != 12 * 8 || g < 1 || zb.len != (Py_ssize_t)g * g * 4) {
        PyErr_SetString(PyExc_ValueError, "facesynth.render._kernels.depth_splat: buffer sizes do not match");
        goto done;
    }
    {
        const float *p = P.buf;
        const double *Md = Mb.buf;
        float M[12];
        for (int i = 0; i < 12; i++)
            M[i] = (float)Md[i];
        float *z = zb.buf;
        Py_ssize_t n = P.len / 12;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++) {
            float X = p[3 * i], Y = p[3 * i + 1], Z = p[3 * i + 2];
            float u = M[0] * X + M[1] * Y + M[2] * Z + M[3];
            float v = M[4] * X + M[5] * Y + M[6] * Z + M[7];
            float w = M[8] * X + M[9] * Y + M[10] * Z + M[11];
            if (!(w != 0.0f))
                continue;
            float x = u / w, y = v / w;
            if (!(x > -1.0f && y > -1.0f && x < (float)g && y < (float)g))
                continue;
            int cx = (int)x, cy = (int)y;
            if (cx < 0 || cy < 0 || cx >= g || cy >= g)
                continue;
            float *c = z + (Py_ssize_t)cy * g + cx;
            if (w < *c)
                *c = w;
        }
        Py_END_ALLOW_THREADS
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&P);
    PyBuffer_Release(&Mb);
    PyBuffer_Release(&zb);
    return result;
}

const char reflect_offsets_doc[] = PyDoc_STR(
"reflect_offsets(bad, inside, g, off) -> None\n\n"
"For every cell of the g x g grid with inside (uint8) set, the offset (cells, float32 (g, g, 2) off)\n"
"to its reflection across the nearest cell where bad (uint8) is 0 (nearest by two raster passes\n"
"that carry each cell's nearest site, 8 neighbours: within a fraction of a cell of the exact\n"
"Euclidean one); where that reflection is bad too (or off the grid), the offset ends one cell\n"
"beyond the nearest site instead. Other cells are left as they are (the caller zeroes off).");

PyObject *reflect_offsets(PyObject *self, PyObject *args)
{
    Py_buffer bad, ins, off;
    int g;
    if (!PyArg_ParseTuple(args, "y*y*iw*", &bad, &ins, &g, &off))
        return NULL;
    PyObject *result = NULL;
    Py_ssize_t nn = (Py_ssize_t)g * g;
    if (g < 1 || bad.len != nn || ins.len != nn || off.len != nn * 8) {
        PyErr_SetString(PyExc_ValueError, "facesynth.render._kernels.reflect_offsets: buffer sizes do not match");
        goto done;
    }
    {
        const uint8_t *b = bad.buf, *in = ins.buf;
        float *o = off.buf;
        int *site = PyMem_RawMalloc((size_t)nn * 2 * sizeof(int));
        if (site == NULL) {
            PyErr_NoMemory();
            goto done;
        }
        Py_BEGIN_ALLOW_THREADS
        const int NONE = -1;
        /* the nearest trusted cell of a bad cell lies inside the bad cells' box grown by one */
        int bx0 = g, by0 = g, bx1 = -1, by1 = -1;
        for (Py_ssize_t i = 0; i < nn; i++) {
            int y = (int)(i / g), x = (int)(i % g);
            site[2 * i] = b[i] ? NONE : x;
            site[2 * i + 1] = b[i] ? NONE : y;
            if (b[i]) {
                bx0 = x < bx0 ? x : bx0;
                bx1 = x > bx1 ? x : bx1;
                by0 = y < by0 ? y : by0;
                by1 = y > by1 ? y : by1;
            }
        }
        bx0 = bx0 > 0 ? bx0 - 1 : 0;
        by0 = by0 > 0 ? by0 - 1 : 0;
        bx1 = bx1 < g - 1 ? bx1 + 1 : g - 1;
        by1 = by1 < g - 1 ? by1 + 1 : g - 1;
/* take neighbour (x + dx, y + dy)'s site for cell (x, y) when it is nearer */
#define FS_TRY(x, y, dx, dy)                                                                         \
    {                                                                                                \
        int nx = (x) + (dx), ny = (y) + (dy);                                                        \
        if (nx >= 0 && nx < g && ny >= 0 && ny < g) {                                                \
            const int *s = site + 2 * ((Py_ssize_t)ny * g + nx);                                     \
            if (s[0] != NONE) {                                                                      \
                int *c = site + 2 * ((Py_ssize_t)(y) * g + (x));                                     \
                long d = (long)(s[0] - (x)) * (s[0] - (x)) + (long)(s[1] - (y)) * (s[1] - (y));        \
                long e = c[0] == NONE ? -1                                                           \
                                      : (long)(c[0] - (x)) * (c[0] - (x)) + (long)(c[1] - (y)) * (c[1] - (y)); \
                if (e < 0 || d < e) {                                                                \
                    c[0] = s[0];                                                                     \
                    c[1] = s[1];                                                                     \
                }                                                                                    \
            }                                                                                        \
        }                                                                                            \
    }
        for (int y = by0; y <= by1; y++) {
            for (int x = bx0; x <= bx1; x++) {
                if (b[(Py_ssize_t)y * g + x]) {
                    FS_TRY(x, y, -1, 0) FS_TRY(x, y, -1, -1) FS_TRY(x, y, 0, -1) FS_TRY(x, y, 1, -1)
                }
            }
            for (int x = bx1; x >= bx0; x--)
                if (b[(Py_ssize_t)y * g + x])
                    FS_TRY(x, y, 1, 0)
        }
        for (int y = by1; y >= by0; y--) {
            for (int x = bx1; x >= bx0; x--) {
                if (b[(Py_ssize_t)y * g + x]) {
                    FS_TRY(x, y, 1, 0) FS_TRY(x, y, 1, 1) FS_TRY(x, y, 0, 1) FS_TRY(x, y, -1, 1)
                }
            }
            for (int x = bx0; x <= bx1; x++)
                if (b[(Py_ssize_t)y * g + x])
                    FS_TRY(x, y, -1, 0)
        }
#undef FS_TRY
        for (Py_ssize_t i = 0; i < nn; i++) {
            if (!in[i] || site[2 * i] == NONE) /* inside cells are bad cells: in the box */
                continue;
            int y = (int)(i / g), x = (int)(i % g);
            float dx = (float)(site[2 * i] - x), dy = (float)(site[2 * i + 1] - y);
            int rx = site[2 * i] + (int)dx, ry = site[2 * i + 1] + (int)dy;
            int back = rx < 0 || rx >= g || ry < 0 || ry >= g || b[(Py_ssize_t)ry * g + rx];
            if (back) {
                float n = sqrtf(dx * dx + dy * dy);
                n = n > 1e-6f ? n : 1e-6f;
                o[2 * i] = dx + dx / n;
                o[2 * i + 1] = dy + dy / n;
            } else {
                o[2 * i] = 2.0f * dx;
                o[2 * i + 1] = 2.0f * dy;
            }
        }
        Py_END_ALLOW_THREADS
        PyMem_RawFree(site);
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&bad);
    PyBuffer_Release(&ins);
    PyBuffer_Release(&off);
    return result;
}

const char occlusion_lookup_doc[] = PyDoc_STR(
"occlusion_lookup(points, idx, Mg, M, zg, off, g, px_per_cell, tol, sd, gap, gap_cells, slack, sel, xy) -> (k, hidden)\n\n"
"For each of the n points points[idx] (float32 (m, 3), int32 idx (n,)): its cell (float64 (3, 4) Mg,\n"
"as depth_splat) and depth; hidden\n"
"when it lies more than tol behind zg (float32 (g, g)) at its nearest cell; moved when the offset\n"
"field off (float32 (g, g, 2), cells; bilinear at the point, 0 beyond the grid) is non-zero there\n"
"and the point is not in front of the occluder; the offset is weighted by smoothstep((gap * gap_cells\n"
"- sd - slack) / slack), at least by -sd (a sample inside the outline): uint8 gap (n,) the point's distance to the head in the view, float32 sd (g, g)\n"
"the cells' signed distance to the head's outline in the photo (bilinear). Writes the moved points'\n"
"indices to int32 sel and\n"
"their photo pixels (float64 (3, 4) M, plus the offset x px_per_cell) to float32 (n, 2) xy; returns\n"
"(moved count, hidden count).");

PyObject *occlusion_lookup(PyObject *self, PyObject *args)
{
    Py_buffer P, ib, Mgb, Mb, zgb, offb, sdb, gapb, selb, xyb;
    int g;
    float ppc, tol, gap_cells, slack;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*iffy*y*ffw*w*", &P, &ib, &Mgb, &Mb, &zgb, &offb, &g, &ppc, &tol, &sdb,
                          &gapb, &gap_cells, &slack, &selb, &xyb))
        return NULL;
    PyObject *result = NULL;
    Py_ssize_t n = ib.len / 4, m = P.len / 12, nn = (Py_ssize_t)g * g;
    int bad_index = 0;
    for (Py_ssize_t i = 0; i < n && !bad_index; i++)
        bad_index = ((const int32_t *)ib.buf)[i] < 0 || ((const int32_t *)ib.buf)[i] >= m;
    if (bad_index || ib.len % 4 || P.len % 12 || Mgb.len != 96 || Mb.len != 96 || g < 2 || zgb.len != nn * 4 || offb.len != nn * 8 ||
        selb.len != n * 4 || xyb.len != n * 8 || sdb.len != nn * 4 || gapb.len != n || !(slack > 0.0f)) {
        PyErr_SetString(PyExc_ValueError, "facesynth.render._kernels.occlusion_lookup: buffer sizes do not match");
        goto done;
    }
    {
        const float *p = P.buf, *zg = zgb.buf, *of = offb.buf, *sd = sdb.buf;
        const int32_t *idx = ib.buf;
        const uint8_t *gap = gapb.buf;
        const double *Gd = Mgb.buf, *Md = Mb.buf;
        float G[12], M[12];
        for (int i = 0; i < 12; i++) {
            G[i] = (float)Gd[i];
            M[i] = (float)Md[i];
        }
        int32_t *sel = selb.buf;
        float *xy = xyb.buf;
        Py_ssize_t k = 0, hidden = 0;
        const float EMPTY = 1e9f;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++) {
            const float *pt = p + 3 * (Py_ssize_t)idx[i];
            float X = pt[0], Y = pt[1], Z = pt[2];
            float w = G[8] * X + G[9] * Y + G[10] * Z + G[11];
            if (!(w > 0.0f))
                continue;
            /* cell coordinates, cell centres at integers (the splat truncated) */
            float cx = (G[0] * X + G[1] * Y + G[2] * Z + G[3]) / w - 0.5f;
            float cy = (G[4] * X + G[5] * Y + G[6] * Z + G[7]) / w - 0.5f;
            if (!(cx > -1.0f && cy > -1.0f && cx < (float)g && cy < (float)g))
                continue; /* off the grid: nothing hides it, the offsets are 0 */
            int nx = round_even(cx), ny = round_even(cy);
            float z = (nx >= 0 && nx < g && ny >= 0 && ny < g) ? zg[(Py_ssize_t)ny * g + nx] : EMPTY;
            int covered = z < EMPTY;
            if (w > z + tol)
                hidden++;
            if (covered && w <= z + tol)
                continue; /* in front of the occluder: seen */
            int x0 = (int)(cx + 1.0f) - 1, y0 = (int)(cy + 1.0f) - 1; /* floor: cx, cy > -1 */
            float fx = cx - (float)x0, fy = cy - (float)y0;
            float ox = 0.0f, oy = 0.0f, dist;
            if (x0 >= 0 && y0 >= 0 && x0 + 1 < g && y0 + 1 < g) {
                const float *q = of + 2 * ((Py_ssize_t)y0 * g + x0);
                const Py_ssize_t r = 2 * (Py_ssize_t)g;
                if (q[0] == 0.0f && q[1] == 0.0f && q[2] == 0.0f && q[3] == 0.0f && q[r] == 0.0f && q[r + 1] == 0.0f &&
                    q[r + 2] == 0.0f && q[r + 3] == 0.0f)
                    continue; /* no offset here: most background pixels */
                float a = (1.0f - fx) * (1.0f - fy), bb = fx * (1.0f - fy), c = (1.0f - fx) * fy, d = fx * fy;
                ox = a * q[0] + bb * q[2] + c * q[r] + d * q[r + 2];
                oy = a * q[1] + bb * q[3] + c * q[r + 1] + d * q[r + 3];
                const float *e = sd + (Py_ssize_t)y0 * g + x0;
                dist = a * e[0] + bb * e[1] + c * e[g] + d * e[g + 1];
            } else {
                dist = (nx >= 0 && nx < g && ny >= 0 && ny < g) ? sd[(Py_ssize_t)ny * g + nx] : 1e4f;
                for (int j = 0; j < 4; j++) {
                    int xx = x0 + (j & 1), yy = y0 + (j >> 1);
                    if (xx < 0 || xx >= g || yy < 0 || yy >= g)
                        continue;
                    float wt = ((j & 1) ? fx : 1.0f - fx) * ((j >> 1) ? fy : 1.0f - fy);
                    const float *q = of + 2 * ((Py_ssize_t)yy * g + xx);
                    ox += wt * q[0];
                    oy += wt * q[1];
                }
            }
            /* a pixel as far from the head in the view as its sample is in the photo: left alone */
            float gt = ((float)gap[i] * gap_cells - dist - slack) / slack;
            gt = gt > -dist ? gt : -dist; /* a sample inside the head's outline moves whatever the gap */
            gt = gt < 0.0f ? 0.0f : (gt > 1.0f ? 1.0f : gt);
            gt = gt * gt * (3.0f - 2.0f * gt);
            ox *= gt;
            oy *= gt;
            if (!(fabsf(ox) > 0.02f || fabsf(oy) > 0.02f))
                continue;
            float u = M[0] * X + M[1] * Y + M[2] * Z + M[3];
            float v = M[4] * X + M[5] * Y + M[6] * Z + M[7];
            float s = M[8] * X + M[9] * Y + M[10] * Z + M[11];
            sel[k] = (int32_t)i;
            xy[2 * k] = u / s + ox * ppc;
            xy[2 * k + 1] = v / s + oy * ppc;
            k++;
        }
        Py_END_ALLOW_THREADS
        result = Py_BuildValue("nn", k, hidden);
    }
done:
    PyBuffer_Release(&P);
    PyBuffer_Release(&ib);
    PyBuffer_Release(&Mgb);
    PyBuffer_Release(&Mb);
    PyBuffer_Release(&zgb);
    PyBuffer_Release(&offb);
    PyBuffer_Release(&sdb);
    PyBuffer_Release(&gapb);
    PyBuffer_Release(&selb);
    PyBuffer_Release(&xyb);
    return result;
}
