"""Shared fixtures: strict JAX settings, a small linear plant and a small nonlinear one."""

import gc
import os

# The suite compiles hundreds of small programs and runs each a few times, so compiling is
# most of its time. XLA's backend optimisation (LLVM) costs more than it saves here (about a
# third of a compile), and its CPU "fusion emitters" compile an SQP loop about twice as slowly
# as the older elemental emitters (run_loop 4.8 -> 2.2 s; test_run.py 117 -> 79 s). The same
# optimised HLO runs either way; users keep XLA's defaults.
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
).strip()

# the commands the tests run keep no compiled programs in the user's cache folder
os.environ["JAXILC_COMPILE_CACHE"] = "off"

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxilc
from jaxilc.demo import servo_plant

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

DT = 0.01
N = 24


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test file. JAX keeps every program a ``jit``
    has compiled, and XLA loads each into memory mappings of its own: a worker that runs half
    the suite passes Linux's limit of 65,530 mappings per process (``vm.max_map_count``), and
    its next compile dies with a segmentation fault."""
    yield
    jax.clear_caches()
    gc.collect()


def same_bits(a, b):
    """Whether two pytrees have the same leaves, bit for bit (dtype, shape, values, NaN included)."""
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        x.dtype == y.dtype and x.shape == y.shape and np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
        for x, y in zip(la, lb))


def circle(n=N, radius=0.01):
    t = np.arange(n) / n
    return jnp.asarray(radius * np.stack([np.sin(2 * np.pi * t), np.cos(2 * np.pi * t) - 1], 1))


def lifted_matrix(n=N, m=2, tau=2.0, cross=0.05, seed=0):
    """A causal lifted linear map (block lower-triangular) with a little cross-coupling."""
    rng = np.random.default_rng(seed)
    lags = np.subtract.outer(np.arange(n), np.arange(n))
    h = np.where(lags >= 0, np.exp(-np.maximum(lags, 0) / tau), 0.0)
    h /= h.sum(1, keepdims=True)
    mix = np.eye(m) + cross * rng.standard_normal((m, m))
    return np.kron(h, mix)


@pytest.fixture(scope="session")
def linear_system():
    """``f(u) = G u + c`` on a circle target, with limits that bind."""
    G = lifted_matrix()
    c = 1e-4 * np.ones(N * 2)

    def plant(u):
        return (jnp.asarray(G) @ u.ravel() + jnp.asarray(c)).reshape(u.shape)

    target = circle()
    problem = jaxilc.TrackingProblem(
        target, DT, Qa=1e6, Ra=1e-2, v_max=0.2, a_max=2.0, j_max=100.0, workspace=(-0.03, 0.03)
    )
    return problem, plant, G, c


@pytest.fixture(scope="session")
def nonlinear_system():
    target = circle(radius=0.002)
    problem = jaxilc.TrackingProblem(target, DT, Qa=1e6, Ra=1e-2, a_max=1.0, j_max=40.0)
    plant = servo_plant(DT, omega_n=2 * np.pi * 8.0, friction=0.3, v_s=0.01)
    model = servo_plant(DT, omega_n=2 * np.pi * 8.0, friction=0.2, v_s=0.01, coupling=0.0)
    return problem, plant, model
