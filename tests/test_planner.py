"""The time-optimal feedrate planner (jaxilc.stage._planner.time_optimal)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxilc  # noqa: F401  (float64)
from jaxilc import stage
from jaxilc.stage._planner import time_optimal

DT, LIMITS = 1 / 400, (2.0, 2.0, 500.0)  # the paper's dt and v/a/j limits
N = 600  # one lap of the letter needs about 430 samples under the limits: 314 are too few


def polyline_distance(y, path):
    """Distance of each point of y to the closed polyline through path (min over segments)."""
    a, b = path, np.roll(path, -1, 0)
    d = b - a
    rel = y[:, None, :] - a[None]
    t = np.clip(np.einsum("nsk,sk->ns", rel, d) / np.einsum("sk,sk->s", d, d), 0.0, 1.0)
    return np.linalg.norm(rel - t[..., None] * d[None], axis=-1).min(axis=1)


def arc_length(u, path):
    """Arc-length position of each sample of u (on the polyline); L once back at path[0]."""
    a, b = path, np.roll(path, -1, 0)
    d = b - a
    S = np.concatenate([[0.0], np.cumsum(np.linalg.norm(d, axis=1))])
    rel = u[:, None, :] - a[None]
    t = np.clip(np.einsum("nsk,sk->ns", rel, d) / np.einsum("sk,sk->s", d, d), 0.0, 1.0)
    seg = np.linalg.norm(rel - t[..., None] * d[None], axis=-1).argmin(axis=1)
    s = S[seg] + t[np.arange(len(u)), seg] * np.linalg.norm(d[seg], axis=1)
    home = np.flatnonzero(np.all(u == path[0], axis=1))
    back = home[home > 0]
    if back.size:
        s[back[0]:] = S[-1]
    return s, S[-1]


def arrival(u, path):
    """Index of the first sample after which u stays at path[0]."""
    return int(np.flatnonzero(np.any(u != path[0], axis=1)).max()) + 1


def check_limits(u, dt=DT, limits=LIMITS):
    for k, lim in zip((1, 2, 3), limits):
        assert np.abs(np.diff(u, k, axis=0)).max() / dt**k <= lim, f"difference {k}"


def square(n_samples, side=0.01):
    """A closed square, counter-clockwise from the origin, at equal arc-length steps."""
    corners = side * np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]], float)
    q = 4 * np.arange(n_samples) / n_samples
    k = q.astype(int)
    return corners[k] + (q - k)[:, None] * (corners[k + 1] - corners[k])


@pytest.fixture(scope="module")
def sim():
    return jax.jit(stage.simulator())


@pytest.fixture(scope="module")
def dynamic_sim():
    # The simulator without its guideway bow (a static, position-only error that no
    # feedrate can change) and without friction (every stop at a corner starts the next
    # stroke from rest, where friction leaves a transient that slowing down makes no
    # smaller), so what remains is what the planner controls: servo lag, mode, Abbe.
    params = stage.StageParams()
    return jax.jit(stage.simulator(params._replace(bow=(0.0, 0.0), coulomb=(0.0, 0.0), stiction=(0.0, 0.0))))


@pytest.fixture(scope="module")
def letter():
    return np.asarray(stage.letter_r(N))


@pytest.fixture(scope="module")
def planned(letter, sim):
    return np.asarray(time_optimal(stage.letter_r(N), sim))


@pytest.fixture(scope="module")
def fastest(letter, sim):
    # one round: the time-optimal lap before any slowing down for the contour tolerance
    return np.asarray(time_optimal(stage.letter_r(N), sim, max_rounds=1))


def test_letter_is_a_valid_lap_within_the_limits(planned, letter):
    assert planned.shape == (N, 2) and planned.dtype == np.float64
    check_limits(planned)
    assert polyline_distance(planned, letter).max() < 1e-9
    assert np.array_equal(planned[0], letter[0])
    assert np.array_equal(planned[-10:], np.tile(letter[0], (10, 1)))  # back home, at rest
    s, L = arc_length(planned, letter)
    assert s[0] == 0.0 and s[-1] == L
    assert np.all(np.diff(s) >= -1e-12)


def test_letter_runs_ahead_slow_on_corners_fast_on_straights(planned, fastest, letter):
    assert arrival(planned, letter) < N
    check_limits(fastest)
    assert polyline_distance(fastest, letter).max() < 1e-9
    end = arrival(fastest, letter)
    assert end < 0.75 * N
    for u in (planned, fastest):
        assert np.sqrt(np.mean(np.sum((u - letter) ** 2, axis=1))) > 1e-3
    speed = np.linalg.norm(np.diff(fastest, axis=0), axis=1) / DT
    assert speed.max() > 2 * np.linalg.norm(np.diff(letter, axis=0), axis=1).max() / DT
    seg = np.roll(letter, -1, 0) - letter
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    turn = np.abs((heading - np.roll(heading, 1) + np.pi) % (2 * np.pi) - np.pi)
    corners = letter[1:][turn[1:] > np.radians(30)]
    assert len(corners) >= 9
    for c in corners:  # nearly at rest on every sharp corner
        near = np.linalg.norm(fastest[1:end] - c, axis=1) < 2e-5
        assert near.any() and speed[: end - 1][near].max() < 0.02


def test_a_tighter_contour_tolerance_is_slower_and_closer(letter, dynamic_sim):
    # the planner slows down where the model's contour error exceeds the tolerance, as far
    # as the lap still fits: a tight tolerance arrives later and deviates less than a loose one
    u = np.asarray(time_optimal(letter, dynamic_sim, tolerance=20e-6))
    check_limits(u)
    loose = np.asarray(time_optimal(letter, dynamic_sim, tolerance=1e-3))
    err, err_loose = (polyline_distance(np.asarray(dynamic_sim(jnp.asarray(v))), letter) for v in (u, loose))
    assert arrival(u, letter) > arrival(loose, letter)
    assert np.sqrt(np.mean(err**2)) < 0.9 * np.sqrt(np.mean(err_loose**2))


def test_the_paper_s_314_samples_are_too_few(sim):
    with pytest.raises(ValueError, match=r"\bn\b"):
        time_optimal(stage.letter_r(314), sim)  # n = 314 by default
    u = np.asarray(time_optimal(stage.letter_r(314), lambda u: u, n=N))
    assert u.shape == (N, 2)
    check_limits(u)


def test_square_with_an_exact_model():
    path = square(100)
    u = np.asarray(time_optimal(path, lambda u: u, n=400))
    check_limits(u)
    assert polyline_distance(u, path).max() < 1e-12
    assert np.array_equal(u[0], path[0]) and np.array_equal(u[-1], path[0])
    s, L = arc_length(u, path)
    assert np.all(np.diff(s) >= -1e-12) and s[-1] == L
    end = arrival(u, path)
    assert end < 300  # a rest-to-rest move per 10 mm side at 2 m/s² alone takes 57 samples
    speed = np.linalg.norm(np.diff(u, axis=0), axis=1) / DT
    for c in square(4):  # the speed at each corner is tiny, on the straights it is not
        near = np.linalg.norm(u[1:end] - c, axis=1) < 1e-5
        assert near.any() and speed[:end - 1][near].max() < 0.02
    assert speed.max() > 0.1
    with pytest.raises(ValueError, match=r"\bn\b"):
        time_optimal(path, lambda u: u, n=200)


def test_tolerance_is_met_by_slowing_down_for_a_lagging_model():
    def lag(u, alpha=0.3):  # a causal first-order filter, y_k = y_{k-1} + alpha (u_k - y_{k-1})
        u = np.asarray(u)
        y = np.empty_like(u)
        y[0] = u[0]
        for k in range(1, len(u)):
            y[k] = y[k - 1] + alpha * (u[k] - y[k - 1])
        return jnp.asarray(y)

    path = square(100)
    fast = np.asarray(time_optimal(path, lag, n=400, max_rounds=1))
    assert polyline_distance(np.asarray(lag(fast)), path).max() > 5e-6
    u = np.asarray(time_optimal(path, lag, n=400, tolerance=5e-6))
    check_limits(u)
    assert polyline_distance(np.asarray(lag(u)), path).max() <= 5e-6
    assert arrival(u, path) > arrival(fast, path)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"path": np.zeros((10, 3))}, "path"),
        ({"path": np.zeros((3, 2))}, "path"),
        ({"path": np.full((10, 2), np.nan)}, "path"),
        ({"n": 0}, "n"),
        ({"n": 2.5}, "n"),
        ({"n": True}, "n"),
        ({"dt": 0.0}, "dt"),
        ({"v_max": -1.0}, "v_max"),
        ({"a_max": 0.0}, "a_max"),
        ({"j_max": np.nan}, "j_max"),
        ({"tolerance": 0.0}, "tolerance"),
        ({"max_rounds": 0}, "max_rounds"),
        ({"model": lambda u: u[:-1]}, "model"),
    ],
)
def test_bad_arguments(kwargs, name):
    args = {"path": square(40), "model": lambda u: u, "n": 400} | kwargs
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        time_optimal(args.pop("path"), args.pop("model"), **args)
