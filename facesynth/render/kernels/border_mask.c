/* Input preparation, part 1 (facesynth.render.source.black_border_mask), plain C (any CPU): the
 * mask of the near-black wedges touching the photo's border in one call instead of many
 * numpy/OpenCV passes, which on a 250 x 250 photo cost more in call overhead than in work.
 * Bit-identical to the OpenCV path.
 */
#include "kernels.h"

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

const char black_border_mask_doc[] = PyDoc_STR(
"black_border_mask(image, H, W, threshold, weak, reach, frame, grow, out) -> bool\n\n"
"The mask of facesynth.render.source.black_border_mask for the uint8 (H, W, 3) image, written 0/1 to\n"
"out (uint8 (H, W)); False (out untouched) when there is none.");

PyObject *black_border_mask(PyObject *self, PyObject *args)
{
    Py_buffer img, out;
    int H, W, thr, weak, reach, frame, grow;
    if (!PyArg_ParseTuple(args, "y*iiiiiiiw*", &img, &H, &W, &thr, &weak, &reach, &frame, &grow, &out))
        return NULL;
    PyObject *result = NULL;
    if (H < 1 || W < 1 || img.len != (Py_ssize_t)H * W * 3 || out.len != (Py_ssize_t)H * W || reach < 0 ||
        frame < 0 || grow < 0) {
        PyErr_SetString(PyExc_ValueError, "facesynth.render._kernels.black_border_mask: buffer sizes do not match");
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
