r"""The case study's stages: the machines the models are identified on.

- ``"precision"``: the physics simulator of the 2-axis precision stage
  (:func:`~jaxilc.stage.simulator`), whose nonlinearity is friction inside the loop;
- ``"hammerstein"``: a stage built so that a window MLP can learn its nonlinearity
  (:func:`hammerstein`), on which LM is ten times worse than NL1: the one the paper's
  hypothesis asks for, "a system with more pronounced nonlinearities".

Each stage has its own shipped weights (``jaxilc/stage/weights/<stage>/``), trained the same
way on its own identification data (``jaxilc train --stage NAME``).
"""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxilc._checks import check_int
from jaxilc.stage._simulator import DT, checked_plant, simulator

STAGES = ("precision", "hammerstein")  #: the case study's stages: the physics simulator, and the Hammerstein stage
WEIGHTS_ROOT = Path(__file__).parent / "weights"


def check_stage(stage) -> str:
    if stage not in STAGES:
        raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
    return stage


def weights_dir(stage: str = "precision") -> Path:
    """The folder of ``stage``'s shipped LM/NL1/NL2 weights."""
    return WEIGHTS_ROOT / check_stage(stage)


def hammerstein(amplitude: float = 600e-6, smooth_velocity: float = 5e-3, hz: float = 8.0, zeta: float = 0.7,
                lags: int = 80):
    r"""A stage whose error is a static nonlinearity of the commanded velocity seen through a
    fixed linear response, per axis:

    .. math::

        y = u + h * \big(A \tanh(\dot u / v_\epsilon)\big), \qquad
        h(t) \propto e^{-\zeta\omega t}\sin(\omega\sqrt{1-\zeta^2}\, t), \quad \textstyle\sum_t h(t) = 1

    (:math:`\dot u` the backward difference of the reference, :math:`\omega = 2\pi` ``hz``,
    ``lags`` samples of :math:`h`; defaults: A = 600 µm, :math:`v_\epsilon` = 5 mm/s, 8 Hz,
    ζ 0.7, 80 lags). An offset of ±A that follows the sign of the commanded velocity and lasts
    while the motion goes one way, like a velocity-feed-forward error on a position loop;
    since it depends on the reference alone, nothing the tracking error does moves it, so a
    window of 80 samples sees all of it. Returns a pure ``u (N, 2) -> y (N, 2)``, metres."""
    for name, value in (("amplitude", amplitude), ("smooth_velocity", smooth_velocity), ("hz", hz)):
        if not value > 0:
            raise ValueError(f"{name} must be positive, got {value}")
    if not 0 < zeta < 1:
        raise ValueError(f"zeta must be in (0, 1), got {zeta}")
    lags = check_int(lags, "lags")
    t = np.arange(lags) * DT
    w = 2 * np.pi * hz
    h = np.exp(-zeta * w * t) * np.sin(w * np.sqrt(1 - zeta**2) * t)
    h = jnp.asarray(h / h.sum())

    def plant(u):
        g = amplitude * jnp.tanh(jnp.diff(u, axis=0, prepend=u[:1]) / DT / smooth_velocity)
        return u + jax.vmap(lambda col: jnp.convolve(col, h)[: u.shape[0]], in_axes=1, out_axes=1)(g)

    return checked_plant(plant, f"Hammerstein stage ({amplitude * 1e6:g} um, {hz:g} Hz)")


@functools.cache
def _plant(stage: str):
    return simulator() if stage == "precision" else hammerstein()


def plant(stage: str = "precision"):
    """The noise-free machine of ``stage`` (one of :data:`STAGES`) with its shipped
    parameters: ``u (N, 2) -> y (N, 2)``, metres (one function per stage, so that the
    programs jitted over it are compiled once)."""
    return _plant(check_stage(stage))
