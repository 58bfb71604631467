"""The numeric leaves of a policy that a ``where`` function picks: what ``study`` sweeps,
``sweep`` grids over and ``tune`` tunes."""

from __future__ import annotations

import equinox as eqx
import jax

from jaxilc._policy import Policy


def pick_leaves(policy: Policy, where, name: str) -> tuple[tuple, bool]:
    """The numeric leaves ``where(policy)`` picks, as a tuple, and whether it picked a tuple;
    ``ValueError`` naming ``name`` otherwise."""
    try:
        picked = where(policy)
    except Exception as err:
        raise ValueError(f"{name}: where(policy) failed: {err}") from err
    several = isinstance(picked, tuple)
    picked = picked if several else (picked,)
    for i, leaf in enumerate(picked):
        if not eqx.is_array(leaf):
            raise ValueError(f"{name}: where(policy) must pick numeric leaves, got {type(leaf).__name__} (leaf {i})")
    return picked, several



def mark_leaves(policy: Policy, where, several: bool, n: int, value=True, other=False):
    """``policy``'s pytree with ``other`` at every leaf and ``value`` at those ``where`` picks
    (``value`` may be a function of the picked leaf's position ``0 … n-1``)."""
    at = value if callable(value) else (lambda _: value)
    marks = tuple(at(i) for i in range(n)) if several else at(0)
    return eqx.tree_at(where, jax.tree.map(lambda _: other, policy), marks)
