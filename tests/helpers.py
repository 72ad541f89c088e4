"""Shared test utilities: central finite differences and log-log slope fits."""

import numpy as np


def central_difference(f, x, rel_step):
    """(f(x + e) - f(x - e)) / 2e with e = rel_step * |x|, for scalar x; f returns an array."""
    e = rel_step * abs(x)
    return (np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2.0 * e)


def fitted_order(sizes, errors):
    """Slope p of log(error) = -p log(size) + c, by least squares."""
    slope, _ = np.polyfit(np.log(np.asarray(sizes, float)), np.log(np.asarray(errors, float)), 1)
    return -slope


def rms_on(t_ref, b_ref, t, b, t_max, n=2000):
    """rms of b - b_ref over [0, t_max], both interpolated linearly on n points."""
    tt = np.linspace(0.0, t_max, n)
    return float(np.sqrt(np.mean((np.interp(tt, t, b) - np.interp(tt, t_ref, b_ref)) ** 2)))
