"""Argument checks at the public boundary.

Every check runs in Python before any tracing. Value checks (finite, sign) only run on
concrete arrays: under ``jax.vmap``/``jax.grad`` a traced weight or step-size parameter
cannot be inspected, and its shape is still checked.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def is_concrete(x) -> bool:
    """True when ``x`` holds values we can look at (not a tracer)."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


def _known(arr) -> bool:
    """Whether the values of ``arr`` can be read now (concrete, not an abstract tracer)."""
    try:
        np.asarray(arr)
        return True
    except jax.errors.ConcretizationTypeError:
        return False
    except jax.errors.TracerArrayConversionError:
        return False


def check_float64() -> None:
    """``RuntimeError`` unless JAX computes in float64 (``jax_enable_x64``), which importing
    jaxilc switches on: with it off, every array would silently become float32."""
    if not jax.config.jax_enable_x64:
        raise RuntimeError("jaxilc computes in float64 (its QP solvers need it), but jax_enable_x64 is off: "
                           "importing jaxilc turns it on, and something turned it off since; call "
                           "jax.config.update('jax_enable_x64', True)")


def as_array(
    x, name: str, *, ndim: int | tuple[int, ...] | None = None, allow_inf: bool = False
) -> jax.Array:
    """``x`` as a float64 array; ``ValueError`` naming ``name`` if malformed or not finite.

    ``allow_inf`` admits ``±inf`` (an absent bound) but never NaN.
    """
    check_float64()
    concrete = is_concrete(x)
    try:
        arr = np.asarray(x, dtype=np.float64) if concrete else jnp.asarray(x, dtype=jnp.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a numeric array, got {type(x).__name__}") from err
    if ndim is not None:
        allowed = (ndim,) if isinstance(ndim, int) else ndim
        if arr.ndim not in allowed:
            raise ValueError(f"{name} must have ndim in {allowed}, got shape {arr.shape}")
    if concrete:
        bad = np.isnan(arr) if allow_inf else ~np.isfinite(arr)
        if bool(np.any(bad)):
            raise ValueError(f"{name} contains NaN" + ("" if allow_inf else " or inf"))
    return jnp.asarray(arr)


def as_trajectory(x, name: str) -> jax.Array:
    """``x`` as a float64 ``(N, m)`` array (N samples by m axes); ``ValueError`` naming
    ``name``, with the likely fix, if it has another number of dimensions."""
    arr = as_array(x, name)
    if arr.ndim != 2:
        hint = f"; for a single axis pass {name}[:, None]" if arr.ndim == 1 else ""
        raise ValueError(f"{name} must be an (N, m) array, N samples (rows) by m axes (columns); "
                         f"got shape {arr.shape}{hint}")
    return arr


def check_int(value, name: str, minimum: int = 1, below: int | None = None) -> int:
    """``value`` as an ``int`` in ``[minimum, below)``; ``ValueError`` naming ``name`` if it is
    not an integer (a bool is not) or out of range."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum or (
        below is not None and value >= below
    ):
        want = "a positive integer" if minimum == 1 and below is None else f"an int >= {minimum}" + (
            "" if below is None else f" and < {below}")
        raise ValueError(f"{name} must be {want}, got {value!r}")
    return int(value)


def check_nonnegative(arr, name: str) -> None:
    if _known(arr) and bool(np.any(np.asarray(arr) < 0)):
        raise ValueError(f"{name} must be non-negative, got {np.asarray(arr)}")


def check_positive(arr, name: str) -> None:
    if _known(arr) and bool(np.any(np.asarray(arr) <= 0)):
        raise ValueError(f"{name} must be positive, got {np.asarray(arr)}")


def check_shape(shape: tuple[int, ...], expected: tuple[int, ...], name: str, what: str) -> None:
    if tuple(shape) != tuple(expected):
        raise ValueError(f"{name} has shape {tuple(shape)} but {what} needs {tuple(expected)}")
