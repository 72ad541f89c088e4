"""Parameter metadata shared by the families (rheologies, sources): one record per parameter.

The command line, the campaign schema and the fit read these records instead of naming the
members, so adding a rheology or a source adds its parameters everywhere at once.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class Parameter:
    """name: as in campaigns and JSON (``nu``, ``mu2_deg``, ``front_amplitude``); field: the
    attribute of the member that holds it; unit: in files (the field may hold another form, see
    ``degrees``); default: file units; bounds: the valid range (file units); help: one line;
    log: fitted in log space (spans decades); degrees: the file value is an angle in degrees whose
    tangent the field holds (``mu2_deg`` -> ``MuI.mu2``); worst: the end of a fitted range
    ("low" or "high") where a run needs the most steps (the smallest CFL step or the longest run),
    at which a calibration plans its largest time grid."""

    name: str
    field: str
    unit: str
    default: float
    bounds: tuple
    help: str = ""
    low_open: bool = False
    high_open: bool = False
    log: bool = False
    degrees: bool = False
    worst: str = "high"

    def to_field(self, value):
        """File units -> the member's field (traceable)."""
        return jnp.tan(jnp.deg2rad(value)) if self.degrees else value

    def to_file(self, value):
        """The member's field -> file units (a Python float)."""
        v = float(value)
        return math.degrees(math.atan(v)) if self.degrees else v

    @property
    def flag(self):
        """The command-line option: --front-amplitude for front_amplitude."""
        return "--" + self.name.replace("_", "-")

    def interval(self):
        lo, hi = self.bounds
        return (f"{'(' if self.low_open else '['}{lo:g}, {hi:g}{')' if self.high_open else ']'}"
                + (f" {self.unit}" if self.unit not in ("", "1") else ""))

    def check(self, value):
        """ValueError naming the parameter, its value and the valid range (file units)."""
        from jaxflow.validation import check_range

        lo, hi = self.bounds
        return check_range(self.name, value, lo, hi, low_open=self.low_open,
                           high_open=self.high_open,
                           unit=self.unit if self.unit not in ("", "1") else "")
