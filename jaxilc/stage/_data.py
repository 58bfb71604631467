r"""Seeded identification data for the stage: five families of references and the
simulator's responses.

Every reference starts at rest, stays inside 95 % of the workspace and is scaled so that
its largest acceleration :math:`|\partial^2 u|` is a random fraction (in [0.2, 1]) of
``a_max`` = 3 m/s², the paper's identification range. The families (:data:`FAMILIES`):

- ``band_limited``: per axis a sum of six sinusoids below 4 Hz, amplitudes rolling off
  like 1/f, random phases;
- ``multisine``: per axis the harmonics of a random base frequency (0.3–0.8 Hz) up to
  4 Hz with equal amplitudes and Schroeder phases (a flat, low-crest-factor spectrum);
- ``chirp``: per axis a sinusoid whose frequency sweeps linearly from 0.3–1 Hz to 2–6 Hz,
  its amplitude falling like 1/f² (constant acceleration amplitude);
- ``point_to_point``: two to five straight moves between random points, each a
  minimum-jerk (quintic) profile of 0.1–0.3 s, separated by dwells of up to 0.1 s;
- ``letter_like``: a random polyline of four to eight strokes, 4–12 mm tall, its corners
  rounded by 0.2–1 mm, traced like the study's time-optimal start: at a path speed of
  a constant speed, slowed where the curvature would ask for more than 3 m/s², within a
  minimum-jerk profile from rest to rest over the trial (then scaled like the others).

:data:`COVERAGE` adds two families shaped like what the study applies, for training data
that cover it (the shipped models are trained on both, beside :data:`TRAINED`):

- ``constant_speed``: a ``letter_like`` polyline traced at constant path speed from the
  first sample to the last, like the study's constant-velocity start: it starts (and
  stops) abruptly;
- ``iterate_like``: the same plus a correction with the spectrum of the ILC iterates:
  per axis twelve sinusoids at random frequencies of 4–40 Hz (the band that the study's
  jerk limit, 500 m/s³ at 2 m/s², leaves open) with equal acceleration amplitudes and
  random phases, their largest acceleration a random 20–100 % of the path's.

:data:`HELD_OUT` names the families the models never see in training; σ is reported on
each family separately (:func:`jaxilc.stage.sigma_table`).
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxilc._checks import check_int
from jaxilc.stage._simulator import DT, simulator

WORKSPACE_HALF = 0.01  # m, the stage's usable half-width on each axis
A_MAX = 3.0  #: the identification data's acceleration limit, m/s² (the paper's σ range)
FAMILIES = ("band_limited", "multisine", "chirp", "point_to_point", "letter_like")  #: the identification families (σ is reported on each)
HELD_OUT = ("letter_like",)  #: families never used in training or validation
TRAINED = tuple(f for f in FAMILIES if f not in HELD_OUT)  #: the identification families (held-out ones aside) the models learn from
COVERAGE = ("constant_speed", "iterate_like")  #: families shaped like the study's inputs (abrupt starts, the iterates' spectrum)


class Dataset(NamedTuple):
    """References ``u`` and measured tool-tip outputs ``y``, both ``(count, n, 2)`` metres."""

    u: jax.Array
    y: jax.Array


def _ramp(t, length=0.1):
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(t / length, 0.0, 1.0))


def _min_jerk(s):
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


def _band_limited(rng, n, f_max=4.0):
    t = np.arange(n) * DT
    freqs = rng.uniform(0.3, f_max, (2, 6))
    amps = rng.uniform(size=(2, 6)) / freqs
    phases = rng.uniform(0, 2 * np.pi, (2, 6))
    return np.sum(amps[..., None] * np.sin(2 * np.pi * freqs[..., None] * t + phases[..., None]), axis=1).T


def _multisine(rng, n, f_max=4.0):
    t = np.arange(n) * DT
    out = []
    for _ in range(2):
        f0 = rng.uniform(0.3, 0.8)
        k = np.arange(1, int(f_max / f0) + 1)
        phases = -np.pi * k * (k - 1) / len(k) + rng.uniform(0, 2 * np.pi)  # Schroeder
        out.append(np.sum(np.sin(2 * np.pi * f0 * k[:, None] * t + phases[:, None]), axis=0))
    return np.stack(out, axis=1)


def _chirp(rng, n):
    t = np.arange(n) * DT
    T = t[-1]
    out = []
    for _ in range(2):
        f_a, f_b = rng.uniform(0.3, 1.0), rng.uniform(2.0, 6.0)
        freq = f_a + (f_b - f_a) * t / T
        phase = 2 * np.pi * (f_a * t + 0.5 * (f_b - f_a) * t**2 / T) + rng.uniform(0, 2 * np.pi)
        out.append(np.sin(phase) / freq**2)
    return np.stack(out, axis=1)


def _point_to_point(rng, n):
    t = np.arange(n) * DT
    path = np.zeros((n, 2))
    here, start = np.zeros(2), rng.uniform(0.0, 0.1)
    for _ in range(rng.integers(2, 6)):
        duration = rng.uniform(0.1, 0.3)
        there = rng.uniform(-1.0, 1.0, 2)
        path += (there - here)[None, :] * _min_jerk((t - start) / duration)[:, None]
        here, start = there, start + duration + rng.uniform(0.0, 0.1)
    return path


def _letter_path(rng):
    """A random polyline of 4-8 strokes, 4-12 mm tall, corners rounded by 0.2-1 mm, sampled
    at 4000 points evenly spaced in arc length."""
    size = rng.uniform(0.004, 0.012)  # m, the letter's height
    corners = np.cumsum(rng.uniform(-0.5, 0.5, (rng.integers(5, 10), 2)), axis=0) * size
    fine = np.concatenate([np.linspace(a, b, 200, endpoint=False) for a, b in itertools.pairwise(corners)]
                          + [corners[-1:]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(fine, axis=0), axis=1))])
    grid = np.linspace(0.0, s[-1], 4000)
    path = np.stack([np.interp(grid, s, fine[:, i]) for i in range(2)], axis=1)
    width = rng.uniform(0.2e-3, 1.0e-3) / (grid[1] - grid[0])  # corner rounding, 0.2-1 mm
    lag = np.arange(-4 * int(width) - 1, 4 * int(width) + 2)
    kernel = np.exp(-0.5 * (lag / width) ** 2)
    kernel /= kernel.sum()
    padded = np.concatenate([np.repeat(path[:1], len(lag), 0), path, np.repeat(path[-1:], len(lag), 0)])
    return np.stack([np.convolve(padded[:, i], kernel, mode="same") for i in range(2)], 1)[len(lag):-len(lag)]


def _constant_speed(rng, n):
    path = _letter_path(rng)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    grid = np.linspace(0.0, arc[-1], n)
    return np.stack([np.interp(grid, arc, path[:, i]) for i in range(2)], axis=1) - path[0]


def _iterate_like(rng, n):
    path = _constant_speed(rng, n)
    t = np.arange(n) * DT
    freqs = rng.uniform(4.0, 40.0, (2, 12))
    phases = rng.uniform(0, 2 * np.pi, (2, 12))
    correction = np.sum(np.sin(2 * np.pi * freqs[..., None] * t + phases[..., None]) / freqs[..., None] ** 2, axis=1).T
    correction -= correction[:1]
    acc = lambda x: np.max(np.abs(np.diff(x, n=2, axis=0)))
    return path + correction * (rng.uniform(0.2, 1.0) * acc(path) / acc(correction))


def _letter_like(rng, n):
    path = _letter_path(rng)
    # feedrate: the path speed, capped by the corners' curvature (slow on corners, fast on straights)
    d1, d2 = np.gradient(path, axis=0), np.gradient(np.gradient(path, axis=0), axis=0)
    ds = np.linalg.norm(d1, axis=1)
    curvature = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(ds, 1e-15) ** 3
    speed = np.minimum(0.1, np.sqrt(A_MAX / np.maximum(curvature, 1e-9)))
    speed = np.convolve(np.pad(speed, 50, mode="edge"), np.ones(101) / 101, mode="same")[50:-50]
    arc = np.concatenate([[0.0], np.cumsum(ds[:-1])])
    time = np.concatenate([[0.0], np.cumsum(np.diff(arc) / (0.5 * (speed[1:] + speed[:-1])))])
    progress = _min_jerk(np.arange(n) / (n - 1))  # the whole trial, from rest to rest
    return np.stack([np.interp(progress, time / time[-1], path[:, i]) for i in range(2)], axis=1) - path[0]


_SHAPES = {"band_limited": _band_limited, "multisine": _multisine, "chirp": _chirp,
           "point_to_point": _point_to_point, "letter_like": _letter_like, "constant_speed": _constant_speed,
           "iterate_like": _iterate_like}


def family_references(family: str, seed: int, count: int, n: int = 314, *, a_max: float = A_MAX) -> jax.Array:
    """``count`` references ``(count, n, 2)`` of ``family`` (one of :data:`FAMILIES` or
    :data:`COVERAGE`), from ``seed``: shaped, started at rest where the family is one of
    :data:`FAMILIES` (a half-cosine ramp over the first 0.1 s where it does not start at rest
    by itself), scaled to a largest acceleration of a random
    fraction in [0.2, 1] of ``a_max``, shrunk where needed to span at most 60 % of the
    workspace, and placed anywhere inside 95 % of it."""
    if family not in FAMILIES + COVERAGE:
        raise ValueError(f"family must be one of {FAMILIES + COVERAGE}, got {family!r}")
    check_int(count, "count")
    n = check_int(n, "n", 8)
    if not a_max > 0:
        raise ValueError(f"a_max must be positive, got {a_max}")
    rng = np.random.default_rng([seed, (FAMILIES + COVERAGE).index(family)])
    t = np.arange(n) * DT
    out = np.empty((count, n, 2))
    for i in range(count):
        shape = _SHAPES[family](rng, n)
        if family in ("band_limited", "multisine", "chirp"):
            shape = (shape - shape[:1]) * _ramp(t)[:, None]
        acc = np.max(np.abs(np.diff(shape, n=2, axis=0))) / DT**2
        shape = shape * (a_max * rng.uniform(0.2, 1.0) / acc)
        span = np.max(np.abs(shape))
        shape = shape * min(1.0, 0.6 * WORKSPACE_HALF / span)
        room = 0.95 * WORKSPACE_HALF
        lo, hi = -room - shape.min(axis=0), room - shape.max(axis=0)
        out[i] = shape + lo + (hi - lo) * rng.uniform(size=2)
    return jnp.asarray(out)


def make_dataset(seed: int, count: int, n: int = 314, *, families=None, noise_std: float = 1e-6,
                 params=None, plant=None) -> Dataset:
    """``count`` references per family in ``families`` (default: :data:`TRAINED`),
    the simulator's outputs (with ``params``; or those of ``plant``, any ``u (n, 2) -> y``)
    plus white measurement noise of ``noise_std`` metres, all from ``seed``; trajectories of
    the families one after another."""
    if plant is not None and params is not None:
        raise ValueError("make_dataset takes params (for the simulator) or plant, not both")
    families = TRAINED if families is None else tuple(families)
    u = jnp.concatenate([family_references(f, seed, count, n) for f in families])
    y = jax.jit(jax.vmap(simulator(params) if plant is None else plant))(u)
    y = y + noise_std * jax.random.normal(jax.random.key(seed), y.shape)
    return Dataset(u, y)


SPLITS = ("train", "validation", "test")


def split(name: str, seed: int = 0, size: int = 40, n: int = 314, **kwargs) -> Dataset:
    """One of the disjoint, seeded :data:`SPLITS`, ``size`` trajectories per family
    (``kwargs`` go to :func:`make_dataset`)."""
    return make_dataset(seed * len(SPLITS) + SPLITS.index(name), size, n, **kwargs)


def splits(seed: int = 0, sizes=(40, 10, 10), n: int = 314, **kwargs) -> dict[str, Dataset]:
    """Disjoint, seeded train / validation / test sets (``sizes`` per family)."""
    return {name: split(name, seed, size, n, **kwargs) for name, size in zip(SPLITS, sizes)}


def max_acceleration(u) -> np.ndarray:
    """Largest :math:`|\\partial^2 u|` of each trajectory, m/s²."""
    return np.max(np.abs(np.diff(np.asarray(u), n=2, axis=-2)) / DT**2, axis=(-2, -1))
