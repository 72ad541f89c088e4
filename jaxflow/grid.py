"""The cell-centred grid of section 4.2 on [0, h]: one object instead of h / nz everywhere.

Z_j = (j - 1/2) dZ, j = 1..nz, with nz dZ = h; faces Z_{j+1/2} = j dZ, j = 0..nz. ``h`` is a leaf
(derivatives with respect to the thickness flow through dZ and the depths), ``nz`` is static.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxflow._pytree import pytree_dataclass, static


@pytree_dataclass
class Grid:
    """h: layer thickness [m]; nz: number of cells."""

    h: object
    nz: int = static()

    @property
    def dz(self):
        """Cell size [m]."""
        return self.h / self.nz

    def centres(self, dtype=None):
        """Z_j [m], shape (nz,)."""
        return (jnp.arange(self.nz, dtype=dtype) + 0.5) * self.dz

    def faces(self, dtype=None):
        """Z_{j+1/2} = j dZ [m], j = 0..nz, shape (nz + 1,)."""
        return jnp.arange(self.nz + 1, dtype=dtype) * self.dz

    def face_depths(self, dtype=None):
        """h - Z_{j+1/2} [m], the depth below the free surface of each face (section 4.5)."""
        return self.h - self.faces(dtype)
