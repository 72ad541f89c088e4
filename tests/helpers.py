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


def assert_matches_central_differences(scalars, x0, argnum, ad, rel_step=1e-6, rtol=1e-4):
    """AD derivatives ``ad`` of scalars(*x0) w.r.t. argument ``argnum`` against central FD.

    Relative step 1e-6: truncation O(1e-12); round-off accumulated over a run divided by the step,
    ~1e-8. The discrete map is piecewise smooth (kinks of the projection and of cell activations,
    about 1e-4 apart in relative parameter), so the stencil sits inside one smooth piece; rtol 1e-4
    keeps two orders of margin over what is observed.
    """
    def along(x):
        args = list(x0)
        args[argnum] = x
        return scalars(*args)

    fd = central_difference(along, x0[argnum], rel_step)
    np.testing.assert_allclose(np.asarray(ad), fd, rtol=rtol, atol=1e-12 * np.abs(fd).max())


def rms_on(t_ref, b_ref, t, b, t_max, n=2000):
    """rms of b - b_ref over [0, t_max]."""
    return rms_difference(t_ref, b_ref, t, b, t_max, n)
