/* Pose refinement (facesynth.render.camera.refine_pose): Levenberg-Marquardt on the sum of
 * squared reprojection errors of n points (no distortion), the objective of
 * cv2.solvePnPRefineLM, with an analytic Jacobian and a rotation update R <- exp([w]x) R. Plain C
 * (any CPU); for ~50 landmarks OpenCV's per-iteration overhead dominates its call.
 */
#include "kernels.h"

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

const char refine_pose_doc[] = PyDoc_STR(
"refine_pose(X, x, K, R, t, max_iter, eps) -> int\n\n"
"Levenberg-Marquardt refinement of the camera pose R (3x3, float64, row-major; updated in place)\n"
"and t (3, float64; in place) minimizing the squared reprojection error of the float64 points X\n"
"(n x 3) against the pixels x (n x 2) with intrinsics K = (fx, fy, cx, cy). Stops after max_iter\n"
"iterations or when an iteration lowers the cost by less than eps of it. Returns (iterations,\n"
"mean reprojection error in pixels).");

PyObject *refine_pose(PyObject *self, PyObject *args)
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
        PyErr_SetString(PyExc_ValueError, "facesynth.render._kernels.refine_pose: buffer sizes do not match");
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
