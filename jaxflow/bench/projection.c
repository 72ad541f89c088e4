/* The projection scheme of jaxflow.schemes.projection, constant viscosity, as a plain C loop.
 *
 * One step is eq. (29) in the conservative form (43) with ghosts U_0 = -U_1, U_{nz+1} = U_nz, then
 * the projection max(., 0); the stop is the first step whose pre-projection maximum is <= 0
 * (located inside the step by linear interpolation), and b is reconstructed after every step by
 * the continuous form of eq. (32) (jaxflow.observables.interface_position, with the capped C0 of
 * resolved_curvature); square roots are taken only where a ramp weight changes, as a C programmer
 * would write it. The loop ends at the stop. This is the reference that
 * `jaxflow bench` compiles with -O3 and times against the jitted scheme; it is checked to give
 * the same b(t).
 */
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

/* The stop inside step n (jaxflow.observables.dense_crossing): the root of the cubic through
 * max U of steps n-3..n, by Newton's method from the linear estimate between m[3] and last. */
static double stop_time(int n, double dt, const double *m, double last) {
    double linear = m[3] / (m[3] - last), s = linear, slope;
    if (n < 3) return (n + linear) * dt;
    for (int it = 0; it < 8; ++it) {
        double p = cubic(m, s, &slope);
        if (!(slope < 0.0)) return (n + linear) * dt;
        s -= p / slope;
        s = s < 0.0 ? 0.0 : (s > 2.0 ? 2.0 : s);
    }
    return (n + s) * dt;
}

int projection_run(double *U, double *work, int nz, int n_steps, double dt, double h, double nu,
                   double S, double C0, double *b, double b0, double *t_stop) {
    double dz = h / nz, r = nu * dt / (dz * dz), sdt = S * dt;
    double maxima[4] = {0.0, 0.0, 0.0, 0.0};
    b[0] = b0;
    *t_stop = -1.0;
    for (int n = 0; n < n_steps; ++n) {
        double m0 = 0.0, m1 = -INFINITY;
        for (int j = 0; j < nz; ++j) m0 = U[j] > m0 ? U[j] : m0;
        maxima[0] = maxima[1]; maxima[1] = maxima[2]; maxima[2] = maxima[3]; maxima[3] = m0;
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
            *t_stop = stop_time(n, dt, maxima, m1);
            return n + 1;
        }
    }
    return n_steps;
}
