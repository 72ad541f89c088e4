"""The interchangeable solvers. Each scheme module answers the same four things, so that the
planner and ``simulate`` never name a scheme:

* ``refusal(scene)``: None, or the one-line reason it cannot run the scene (asked when the scheme
  is requested by name);
* ``make_plan(scene, settings)``: its :class:`~jaxflow.timegrid.Plan` from the settings every
  scheme shares (:class:`~jaxflow.timegrid.Settings`, checked by :func:`jaxflow.plan`);
* ``check_plan(scene, plan)``: refuse a scene of the wrong kind for a plan made earlier;
* ``solve(scene, plan)``: the :class:`~jaxflow.solution.Solution`;

and declares ``STEPPINGS``, the steppings it accepts.
"""

from jaxflow.schemes import exact, moving_interface, projection

SCHEMES = {"analytic": exact, "projection": projection, "moving-interface": moving_interface}
SOLVERS = {name: module.solve for name, module in SCHEMES.items()}
