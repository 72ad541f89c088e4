"""The interchangeable solvers. Each module exposes ``solve(scene, plan) -> Solution``."""

from jaxflow.schemes import exact, projection

SOLVERS = {"analytic": exact.solve, "projection": projection.solve}
