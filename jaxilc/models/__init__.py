"""Reusable model pieces: lifted linear models fitted by least squares."""

from jaxilc.models._lifted import LiftedLinear as LiftedLinear
from jaxilc.models._lifted import fit_lifted_linear as fit_lifted_linear
