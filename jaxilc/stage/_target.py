"""The letter-'r' target: the outline of a lower-case 'r', one lap at constant path speed."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxilc._checks import check_int
from jaxilc.stage._simulator import DT

# Geometry in millimetres before scaling (x to the right, y up): a stem x in [0, 2],
# y in [0, 10], and a shoulder that is a quarter ring about O with outer radius RO and
# inner radius RI, ending in a short arm. Sharp corners where straight pieces meet.
_O = np.array([4.5, 6.5])
_RO, _RI = 3.5, 1.8
_ARM_END = 6.0
_SCALE_M = 1.5e-3  # metres per drawing unit: the letter is 9 mm wide, 15 mm tall


def _pieces():
    """The closed outline as straight segments and arcs, counter-clockwise from (0, 0)."""
    notch = _O[1] + np.sqrt(_RO**2 - (2.0 - _O[0]) ** 2)  # outer arc meets the stem's top right
    start_angle = np.arctan2(notch - _O[1], 2.0 - _O[0])
    top, inner_top = _O[1] + _RO, _O[1] + _RI
    line = lambda a, b: ("line", np.array(a, float), np.array(b, float))
    return [
        line((2.0, 0.0), (2.0, _O[1])),  # stem, right edge, up to the shoulder's underside
        line((2.0, _O[1]), (_O[0] - _RI, _O[1])),
        ("arc", _RI, np.pi, np.pi / 2),  # shoulder underside, inner arc
        line((_O[0], inner_top), (_ARM_END, inner_top)),  # arm, underside
        line((_ARM_END, inner_top), (_ARM_END, top)),  # arm end
        line((_ARM_END, top), (_O[0], top)),  # arm, top
        ("arc", _RO, np.pi / 2, start_angle),  # shoulder, outer arc
        line((2.0, notch), (2.0, 10.0)),  # notch between shoulder and stem top
        line((2.0, 10.0), (0.0, 10.0)),  # stem top
        line((0.0, 10.0), (0.0, 0.0)),  # stem, left edge
        line((0.0, 0.0), (2.0, 0.0)),  # stem foot
    ]


def _length(piece):
    if piece[0] == "line":
        return float(np.linalg.norm(piece[2] - piece[1]))
    _, r, a0, a1 = piece
    return abs(a1 - a0) * r


def _point(piece, s):
    if piece[0] == "line":
        _, a, b = piece
        return a + (b - a) * (s / np.linalg.norm(b - a))
    _, r, a0, a1 = piece
    angle = a0 + np.sign(a1 - a0) * s / r
    return _O + r * np.array([np.cos(angle), np.sin(angle)])


def round_corners(path, width: float) -> jnp.ndarray:
    """A closed lap ``path (P, 2)`` with its corners rounded: periodic Gaussian smoothing
    with standard deviation ``width`` samples, resampled at ``P`` equal arc lengths."""
    path = np.asarray(path)
    P = len(path)
    lag = np.arange(P) - P // 2
    kernel = np.exp(-0.5 * (lag / width) ** 2)
    kernel = np.fft.ifftshift(kernel / kernel.sum())
    smooth = np.real(np.fft.ifft(np.fft.fft(path, axis=0) * np.fft.fft(kernel)[:, None], axis=0))
    lap = np.vstack([smooth, smooth[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(lap, axis=0), axis=1))])
    grid = np.arange(P) * s[-1] / P
    return jnp.asarray(np.stack([np.interp(grid, s, lap[:, i]) for i in range(2)], axis=1))


def letter_r(n: int = 314, *, scale: float = 1.0, rounding: float = 0.0) -> jnp.ndarray:
    """The 'r' outline, shape ``(n, 2)`` in metres: ``n`` equally spaced samples of one
    closed lap (the sample after the last would be the first), centred on the origin.

    At ``scale = 1`` the letter is 9 mm wide and 15 mm tall, the path about 50 mm long: at
    400 Hz the default 314 samples take 0.785 s, about 0.065 m/s, and its sharp corners ask
    for far more than 2 m/s². ``rounding > 0`` rounds the corners
    (:func:`round_corners`, a Gaussian of that many samples). The study's target is
    :func:`target`.
    """
    n = check_int(n, "n", 8)
    if not scale > 0:
        raise ValueError(f"scale must be positive, got {scale}")
    if not rounding >= 0:
        raise ValueError(f"rounding must be non-negative, got {rounding}")
    pieces = _pieces()
    lengths = np.array([_length(p) for p in pieces])
    ends = np.cumsum(lengths)
    s = np.arange(n) * ends[-1] / n
    which = np.searchsorted(ends, s, side="right")
    starts = ends - lengths
    pts = np.array([_point(pieces[i], si - starts[i]) for i, si in zip(which, s)])
    pts = (pts - 0.5 * (pts.min(0) + pts.max(0))) * _SCALE_M * scale
    return round_corners(pts, rounding) if rounding > 0 else jnp.asarray(pts)


TARGET_SCALE = 0.2  #: the study's letter, relative to the 9 x 15 mm drawing (docs/reproduction.md, the floor ablation)
TARGET_ROUNDING = 4.0  #: the study's corner rounding, samples


def target(n: int = 314) -> jnp.ndarray:
    """Ξ, the study's target: :func:`letter_r` at :data:`TARGET_SCALE` with its corners
    rounded by :data:`TARGET_ROUNDING` samples, chosen by the floor ablation so that the
    converged error can fall below the paper's 32.1 µm refined start."""
    return letter_r(n, scale=TARGET_SCALE, rounding=TARGET_ROUNDING)


WORKSPACE = ((-0.01, -0.01), (0.01, 0.01))  #: the stage's usable box for the tool tip, m


def problem(n: int = 314, *, scale: float = TARGET_SCALE, rounding: float = TARGET_ROUNDING):
    """The paper's problem on the letter 'r' (by default the study's :func:`target`; other
    sizes and corner roundings as in :func:`letter_r`): Qa = 1e6·I, Ra = 1e-2·I, v/a/j
    limits 2 m/s, 2 m/s², 500 m/s³, the :data:`WORKSPACE` box, dt = 1/400 s."""
    import jaxilc  # the front door (the wing builds on the core)

    return jaxilc.TrackingProblem(
        letter_r(n, scale=scale, rounding=rounding), DT, Qa=1e6, Ra=1e-2, v_max=2.0, a_max=2.0, j_max=500.0,
        workspace=WORKSPACE,
    )
