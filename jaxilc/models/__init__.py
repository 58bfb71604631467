"""Reusable model pieces: lifted linear models (least squares) and a windowed-history
Flax MLP with its optax training loop."""

from jaxilc.models._lifted import LiftedLinear as LiftedLinear
from jaxilc.models._lifted import fit_lifted_linear as fit_lifted_linear
from jaxilc.models._windowed import FitReport as FitReport
from jaxilc.models._windowed import WindowedMLP as WindowedMLP
from jaxilc.models._windowed import as_plant as as_plant
from jaxilc.models._windowed import fit as fit
from jaxilc.models._windowed import history_windows as history_windows
from jaxilc.models._windowed import windowed_jacobian as windowed_jacobian
