"""Shared test utilities: central finite differences, and the package's convergence tools."""

import numpy as np

from jaxflow.convergence import (
    fitted_order,  # noqa: F401
    rms_difference,
)


def central_difference(f, x, rel_step):
    """(f(x + e) - f(x - e)) / 2e with e = rel_step * |x|, for scalar x; f returns an array."""
    e = rel_step * abs(x)
    return (np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2.0 * e)


def rms_on(t_ref, b_ref, t, b, t_max, n=2000):
    """rms of b - b_ref over [0, t_max]."""
    return rms_difference(t_ref, b_ref, t, b, t_max, n)
