"""Shared test utilities: central finite differences, and the package's convergence tools."""

import numpy as np

from jaxflow.convergence import (
    fitted_order,  # noqa: F401
    rms_difference,
)

#: A coarse campaign (nz = 10) over a data set, its free and fixed parameters to fill in.
SMALL_CAMPAIGN = """[campaign]
dataset = "{dataset}"
nz = 10
[parameters]
{parameters}
[fixed]
{fixed}
[optimizer]
steps = 40
"""


def central_difference(f, x, rel_step):
    """(f(x + e) - f(x - e)) / 2e with e = rel_step * |x|, for scalar x; f returns an array."""
    e = rel_step * abs(x)
    return (np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2.0 * e)


def assert_matches_central_differences(scalars, x0, argnum, ad, rel_step=1e-8, rtol=1e-4):
    """AD derivatives ``ad`` of scalars(*x0) w.r.t. argument ``argnum`` against central FD.

    The discrete map is piecewise smooth: the projection max(., 0) and the cell activations put
    kinks about 1e-4 apart in relative parameter, and a stencil that straddles one measures the
    average slope of two pieces (one-sided differences at relative step 1e-6 were seen to differ
    by 6e-4 relative next to such a kink, while steps of 3e-8 agreed with AD to 1e-9). Relative
    step 1e-8 keeps the stencil inside one smooth piece except with probability ~1e-4, with
    truncation O(1e-16) and round-off (eps |f| / (step |f'|)) about 1e-9 relative for the
    observables tested; rtol 1e-4 is then five orders above the expected FD error.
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
