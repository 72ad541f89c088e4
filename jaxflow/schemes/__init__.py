"""The interchangeable solvers. Each module exposes ``solve(scene, plan) -> Solution``."""

from jaxflow.schemes import exact, moving_interface, projection

SOLVERS = {"analytic": exact.solve, "projection": projection.solve,
           "moving-interface": moving_interface.solve}
