"""Calibration: data sets, campaigns, a differentiable misfit, Optax fits and their uncertainty.

This package depends on the solver and never the reverse.
"""

from jaxflow.calibrate.campaign import Campaign as Campaign
from jaxflow.calibrate.campaign import load_campaign as load_campaign
from jaxflow.calibrate.compare import compare as compare
from jaxflow.calibrate.data import Dataset as Dataset
from jaxflow.calibrate.data import load_dataset as load_dataset
from jaxflow.calibrate.design import design as design
from jaxflow.calibrate.fit import calibrate as calibrate
from jaxflow.calibrate.model import Misfit as Misfit
from jaxflow.calibrate.sample import sample as sample  # needs BlackJAX only when called

__all__ = ["Campaign", "Dataset", "Misfit", "calibrate", "compare", "design", "load_campaign",
           "load_dataset", "sample"]
