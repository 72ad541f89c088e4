/* The projection scheme of jaxflow.schemes.projection, constant viscosity, as a plain C loop.
 *
 * One step is eq. (29) in the conservative form (43) with ghosts U_0 = -U_1, U_{nz+1} = U_nz, then
 * the projection max(., 0); the stop is the first step whose pre-projection maximum is <= 0
 * (placed inside the step as the scheme places it, stop_time below), and b is reconstructed
 * after every step by the continuous form of eq. (32) (jaxflow.observables.interface_position,
 * with the capped C0 of resolved_curvature); square roots are taken only where a ramp weight changes, as a C programmer
 * would write it. The loop ends at the stop. This is the reference that
 * `jaxflow bench` compiles with -O3 and times against the jitted scheme; it is checked to give
 * the same b(t).
 */
#include <float.h>
#include <math.h>

static double ramp(double x) {
    if (x <= 1.0) return 0.0;
    if (x >= 4.0) return 1.0;
    double s = sqrt(x) - 1.0;
    if (s > 1.0) s = 1.0;
    return s * s * (3.0 - 2.0 * s);
}

static double interface(const double *U, int nz, double h, double C0) {
    double dz = h / nz, thr = 0.5 * C0 * dz * dz, b = 0.0, psi_prev = 0.0, resting = 0.0;
    for (int j = 0; j < nz; ++j) {
        double x = U[j] / thr, psi = ramp(x);
        if (psi != psi_prev)
            b += (psi - psi_prev) * ((j + 0.5) * dz - (U[j] > 0.0 ? sqrt(2.0 * U[j] / C0) : 0.0));
        psi_prev = psi;
        x = x < 0.0 ? 0.0 : (x > 1.0 ? 1.0 : x);
        resting += 1.0 - x * x * (3.0 - 2.0 * x);
    }
    b += (1.0 - psi_prev) * h;
    double floor_ = (resting - 1.5) * dz;
    if (b < floor_) b = floor_;
    return b < 0.0 ? 0.0 : (b > h ? h : b);
}

/* U: initial velocities (nz), overwritten by the final state; work: nz doubles of scratch;
 * b: n_steps + 1 outputs. Returns the number of steps taken; *t_stop is -1 if no stop. */
/* The cubic through m[0..3] at s = -3..0 (Lagrange form) and its derivative. */
static double cubic(const double *m, double s, double *slope) {
    static const double nodes[4] = {-3.0, -2.0, -1.0, 0.0};
    double value = 0.0, d = 0.0;
    for (int j = 0; j < 4; ++j) {
        double w = 1.0, dw = 0.0;
        for (int k = 0; k < 4; ++k) {
            if (k == j) continue;
            double f = (s - nodes[k]) / (nodes[j] - nodes[k]);
            dw = dw * f + w / (nodes[j] - nodes[k]);
            w *= f;
        }
        value += m[j] * w;
        d += m[j] * dw;
    }
    *slope = d;
    return value;
}

/* The determinant of the 3 x 3 matrix with columns a, b, c. */
static double det3(const double *a, const double *b, const double *c) {
    return a[0] * (b[1] * c[2] - b[2] * c[1]) - b[0] * (a[1] * c[2] - a[2] * c[1])
         + c[0] * (a[1] * b[2] - a[2] * b[1]);
}

/* c0 of the least-squares quadratic in x = (s - r) / span through m[0..q-1] at s = 1-q..0
 * with weights (4 x (1 + x))^2 on -1 < x < 0 (jaxflow.observables.smooth_crossing), by Cramer's
 * rule on the normal equations. */
static double fit(const double *m, int q, double span, double r) {
    double g[3][3] = {{0.0}}, y[3] = {0.0};
    for (int j = 0; j < q; ++j) {
        double x = ((double)(j + 1 - q) - r) / span;
        if (!(x > -1.0 && x < 0.0)) continue;
        double w = 4.0 * x * (1.0 + x), a[3] = {1.0, x, x * x};
        w *= w;
        for (int u = 0; u < 3; ++u) {
            y[u] += w * a[u] * m[j];
            for (int v = 0; v < 3; ++v) g[v][u] += w * a[u] * a[v];
        }
    }
    return det3(y, g[1], g[2]) / det3(g[0], g[1], g[2]);
}

static double fit_slope(const double *m, int q, double span, double r) {
    return (fit(m, q, span, r + 1e-5) - fit(m, q, span, r - 1e-5)) / 2e-5;
}

/* The stop inside step n: the root of the cubic through max U of steps n-3..n by Newton's
 * method from the linear estimate between m[q-1] and last (jaxflow.observables.dense_crossing),
 * refined, once q = span + 4 moving samples exist, by the root of smooth_crossing's fit through
 * m[0..q-1] (steps n-q+1..n): the chord method from the cubic's root, then one Newton step,
 * the slopes by central differences. */
static double stop_time(int n, double dt, const double *m, int q, int span, double last) {
    double linear = m[q - 1] / (m[q - 1] - last), s = linear, slope;
    if (n < 3) return (n + linear) * dt;
    for (int it = 0; it < 8; ++it) {
        double p = cubic(m + q - 4, s, &slope);
        if (!(slope < 0.0)) { s = linear; break; }
        s -= p / slope;
        s = s < 0.0 ? 0.0 : (s > 2.0 ? 2.0 : s);
    }
    if (n < q - 1) return (n + s) * dt;
    double r = s < -2.0 ? -2.0 : (s > 2.0 ? 2.0 : s), largest = 0.0, d;
    for (int j = 0; j < q; ++j) largest = fabs(m[j]) > largest ? fabs(m[j]) : largest;
    d = fit_slope(m, q, span, r);
    double chord = d < 0.0 ? d : -1.0;
    for (int it = 0; it < 4; ++it) {
        r -= fit(m, q, span, r) / chord;
        r = r < -2.0 ? -2.0 : (r > 2.0 ? 2.0 : r);
    }
    d = fit_slope(m, q, span, r);
    double c0 = fit(m, q, span, r);
    if (!(d < 0.0 && fabs(c0) <= sqrt(DBL_EPSILON) * largest)) return (n + s) * dt;
    return (n + r - c0 / d) * dt;
}

int projection_run(double *U, double *work, int nz, int n_steps, double dt, double h, double nu,
                   double S, double C0, double *b, double b0, double *t_stop, int span,
                   double *ring, double *window) {
    /* ring: max U of the last q = span + 4 profiles, at ring[n % q]; window: q doubles */
    int q = span + 4;
    double dz = h / nz, r = nu * dt / (dz * dz), sdt = S * dt;
    b[0] = b0;
    *t_stop = -1.0;
    for (int n = 0; n < n_steps; ++n) {
        double m0 = 0.0, m1 = -INFINITY;
        for (int j = 0; j < nz; ++j) m0 = U[j] > m0 ? U[j] : m0;
        ring[n % q] = m0;
        for (int j = 0; j < nz; ++j) {
            double below = j > 0 ? U[j - 1] : -U[0];
            double above = j < nz - 1 ? U[j + 1] : U[nz - 1];
            double v = U[j] + r * (above - 2.0 * U[j] + below) - sdt;
            m1 = v > m1 ? v : m1;
            work[j] = v > 0.0 ? v : 0.0;
        }
        for (int j = 0; j < nz; ++j) U[j] = work[j];
        b[n + 1] = interface(U, nz, h, C0);
        if (m0 > 0.0 && m1 <= 0.0) {
            for (int j = 0; j < q; ++j) window[j] = n + 1 + j >= q ? ring[(n + 1 + j) % q] : 0.0;
            *t_stop = stop_time(n, dt, window, q, span, m1);
            return n + 1;
        }
    }
    return n_steps;
}
