"""Leaves that a jitted function passes through unchanged, kept out of its output.

A jitted function returns new buffers for every output, so a large leaf that it only passes
through (a factorisation kept for a whole run) would be copied at every call. Inside the
trace, ``changed`` marks such leaves ``None`` (they are the input's very tracer); outside,
``restore`` puts the caller's own leaves back.
"""

from __future__ import annotations

import jax


def changed(new, old):
    """``new`` with ``None`` at every leaf that is ``old``'s very leaf (passed through)."""
    return jax.tree.map(lambda a, b: None if a is b else a, new, old)


def restore(new, old):
    """``new`` from :func:`changed`, with ``old``'s leaves back at its ``None`` leaves."""
    return jax.tree.map(lambda a, b: b if a is None else a, new, old, is_leaf=lambda a: a is None)
