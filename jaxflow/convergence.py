"""Small tools for convergence studies: differences between runs, fitted orders."""

from __future__ import annotations

import numpy as np


def rms_difference(t_a, b_a, t_b, b_b, t_max, n=2000):
    """rms of b_b - b_a over [0, t_max], both interpolated linearly on n points."""
    tt = np.linspace(0.0, t_max, n)
    return float(np.sqrt(np.mean((np.interp(tt, np.asarray(t_b), np.asarray(b_b))
                                  - np.interp(tt, np.asarray(t_a), np.asarray(b_a))) ** 2)))


def fitted_order(sizes, errors):
    """p in error ~ size^(-p), by least squares on the logarithms."""
    slope, _ = np.polyfit(np.log(np.asarray(sizes, float)), np.log(np.asarray(errors, float)), 1)
    return float(-slope)
