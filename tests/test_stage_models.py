"""The case study's shipped models and initial inputs (jaxilc.stage)."""

import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxilc
from jaxilc import stage
from jaxilc.models import as_plant
from jaxilc.stage import _models
from jaxilc.stage._data import HELD_OUT, family_references


@pytest.mark.parametrize("name", stage.MODELS)
@pytest.mark.parametrize("which", stage.STAGES)
def test_shipped_models_load_and_run_without_training(name, which):
    model = stage.load_model(name, stage=which)
    u = family_references(HELD_OUT[0], 99, 1)[0]  # a family never trained on
    y, truth = jax.jit(model)(u), jax.jit(stage.plant(which))(u)
    assert y.shape == (314, 2) and bool(jnp.all(jnp.isfinite(y)))
    # a prediction of the stage: closer to what it does than the reference is (NL: far closer)
    error, raw = float(jnp.std(y - truth)), float(jnp.std(u - truth))
    assert error < (0.9 if name == "lm" else 0.3) * raw
    u = stage.letter_r(120)
    F = jaxilc.model_jacobian(model, u)
    assert F.shape == (240, 240) and bool(jnp.all(jnp.isfinite(F)))
    blocks = np.asarray(F).reshape(120, 2, 120, 2).transpose(0, 2, 1, 3)
    assert np.all(blocks[np.triu_indices(120, 1)] == 0)  # causal


@pytest.mark.parametrize("name,window", [("nl1", 80), ("nl2", 200)])
def test_nl_windows_are_really_80_and_200_samples(name, window):
    mlp = stage.load_mlp(name)
    assert mlp.window == window
    term = jax.jit(as_plant(mlp))  # NL = LM + this term
    u = stage.letter_r(400)
    bumped = u.at[50].add(2e-4)
    dy = np.abs(np.asarray(term(bumped) - term(u))).max(axis=1)
    assert np.all(dy[:50] == 0) and dy[50] > 0
    assert np.all(dy[50 + window :] == 0)  # older than the window: no effect
    assert dy[50 : 50 + window].max() > 0


def test_sigma_table_ordering_of_the_shipped_models():
    from jaxilc.stage._data import FAMILIES

    sigma = stage.sigma_table()
    assert set(sigma) == set(stage.MODELS)
    assert all(set(row) == {*FAMILIES, "trained", "held_out"} for row in sigma.values())
    # the paper's ordering, on the trained families and on the held-out one
    for part in ("trained", "held_out"):
        assert sigma["lm"][part] > 1.5 * sigma["nl1"][part], part
    assert sigma["nl2"]["held_out"] < sigma["nl1"]["held_out"]


def test_on_the_hammerstein_stage_the_window_mlps_are_far_better_than_lm():
    # the stage made for the paper's hypothesis: its nonlinearity is all inside NL1's window
    sigma = stage.sigma_table(stage="hammerstein")
    for part in ("trained", "held_out"):
        assert sigma["lm"][part] > 5 * sigma["nl1"][part], part
        assert sigma["lm"][part] > 5 * sigma["nl2"][part], part


def test_errors_along_a_runs_inputs_are_each_pairs_sigma_per_input():
    u0 = stage.initial_input("constant_velocity")
    u = jnp.stack([jnp.stack([u0, 0.9 * u0, u0 + 1e-4])] * 2)  # (2 realizations, 3 iterates, N, 2)
    along = stage.errors_along(u)
    assert set(along) == {f"{a} - {b}" for a, b in stage.PAIRS_ALONG}
    machines = {"stage": stage.simulator(), **{name: stage.load_model(name) for name in stage.MODELS}}
    for a, b in stage.PAIRS_ALONG:
        got = along[f"{a} - {b}"]
        assert got.shape == (2, 3)
        for k in range(3):
            direct = 1e6 * np.std(np.asarray(machines[a](u[0, k])) - np.asarray(machines[b](u[0, k])))
            np.testing.assert_allclose(got[0, k], direct, rtol=1e-9)
        np.testing.assert_array_equal(got[0], got[1])


def test_saved_and_loaded_weights_give_identical_outputs(tmp_path):
    u = stage.letter_r(64)
    lm = _models.read_lm(stage.weights_dir() / "lm.npz")
    mlp = stage.load_mlp("nl1")
    _models.save_lm(tmp_path / "lm.npz", lm)
    _models.save_mlp(tmp_path / "nl1.npz", mlp, _models.DEFAULT_TRAINING.hidden, {})
    np.testing.assert_array_equal(stage.load_model("nl1", tmp_path)(u), stage.load_model("nl1")(u))
    np.testing.assert_array_equal(stage.load_model("lm", tmp_path)(u), stage.load_model("lm")(u))


def test_missing_or_corrupt_weights_say_how_to_regenerate(tmp_path):
    with pytest.raises(FileNotFoundError, match="jaxilc train"):
        stage.load_model("lm", tmp_path)
    shutil.copy(stage.weights_dir() / "lm.npz", tmp_path / "lm.npz")
    with pytest.raises(FileNotFoundError, match="missing.*jaxilc train"):
        stage.load_model("nl2", tmp_path)
    data = (stage.weights_dir() / "nl2.npz").read_bytes()
    (tmp_path / "nl2.npz").write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(ValueError, match="corrupt.*jaxilc train"):
        stage.load_model("nl2", tmp_path)
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF  # one flipped byte inside a parameter array
    (tmp_path / "nl2.npz").write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="corrupt"):
        stage.load_model("nl2", tmp_path)
    shutil.copy(stage.weights_dir() / "nl1.npz", tmp_path / "nl2.npz")  # the wrong window
    with pytest.raises(ValueError, match="window 80"):
        stage.load_model("nl2", tmp_path)


def test_models_reject_bad_names_and_inputs():
    with pytest.raises(ValueError, match="'lm', 'nl1', 'nl2'"):
        stage.load_model("nl3")
    model = stage.load_model("lm")
    with pytest.raises(ValueError, match="u must have shape"):
        model(jnp.zeros((10, 3)))
    with pytest.raises(ValueError, match="u contains NaN"):
        model(jnp.full((10, 2), jnp.nan))
    with pytest.raises(ValueError, match="u must have ndim"):
        stage.simulator()(jnp.zeros(10))
    with pytest.raises(ValueError, match="constant_velocity"):
        stage.initial_input("fastest")


@pytest.fixture(scope="module")
def inputs():
    return {kind: stage.initial_input(kind) for kind in stage.INITIAL_INPUTS}


def _rms_um(y, target):
    return float(jnp.sqrt(jnp.mean(jnp.sum((y - target) ** 2, axis=1)))) * 1e6


def test_initial_inputs_within_limits_and_ordered(inputs):
    problem = stage.problem()
    xi = problem.target
    np.testing.assert_array_equal(inputs["constant_velocity"], xi)
    nl1 = jax.jit(stage.load_model("nl1"))
    for kind in ("time_optimal", "refined"):
        u = inputs[kind]
        assert u.shape == (314, 2)
        assert float(problem.constraint_violation(u)) <= 1e-9, kind
    # time-optimal runs ahead of the time-indexed target on the straights, behind it on the corners
    assert _rms_um(inputs["time_optimal"], xi) > 100
    # the refined input, solved offline on NL1 inside a deviation tube, is closer on NL1
    assert _rms_um(nl1(inputs["refined"]), xi) < 0.6 * _rms_um(nl1(inputs["time_optimal"]), xi)


@pytest.mark.parametrize("name", stage.MODELS)
def test_shipped_jacobians_equal_jacfwd(name):
    u = stage.letter_r(90)
    expected = jaxilc.model_jacobian(stage.load_model(name), u)
    np.testing.assert_allclose(stage.load_jacobian(name)(u), expected, rtol=1e-9, atol=1e-12)


def test_refinement_is_the_smoothest_input_inside_its_tube():
    # on a plant with lag, the refinement tightens the tube as far as it can and returns an
    # input whose output stays inside; the constraint binds and no tighter tube was met
    from jaxilc.stage._inputs import refine

    t = np.arange(120) * stage.DT
    path = jnp.asarray(np.stack([2e-3 * np.sin(2 * np.pi * 2 * t), 1e-3 * np.cos(2 * np.pi * 3 * t)], 1))

    def plant(u):
        return 0.5 * u + 0.5 * jnp.concatenate([u[:1], u[:-1]])  # half a sample of lag

    tubes = (1e-3, 3e-4, 1e-4, 1e-9)
    u, tube = refine(path, plant, None, path, tubes=tubes)
    dev = np.abs(np.asarray(plant(u) - path))
    assert tube == 1e-4 and dev.max() <= 1.01 * tube and dev.max() > 0.5 * tube
    # a bound below what the start meets: the walk in from the start's own deviation
    # (31 um) goes as far as it can, short of 1 nm, and says where it stopped
    u, tube = refine(path, plant, None, path, tubes=(1e-9,))
    dev = np.abs(np.asarray(plant(u) - path))
    assert 1e-9 < tube < 3e-5 and dev.max() <= 1.01 * tube
    with pytest.raises(RuntimeError, match="met none of the deviation bounds"):
        refine(path, plant, None, path, tubes=(1e-3,), v_max=1e-3)  # no input within the v limit


def test_refinement_walks_in_from_a_start_beyond_its_widest_bound():
    # the 9 x 15 mm letter with sharp corners: the time-optimal start lies millimetres from it
    # on NL1, beyond the widest bound (1 mm); the walk in (halving from the start's own
    # deviation) gets as close as it can, down to that bound, and says how close
    from jaxilc.stage._inputs import refine

    letter = {"scale": 1.0, "rounding": 0.0}
    u0, path = stage.initial_input("time_optimal", **letter), stage.problem(**letter).target
    nl1 = stage.load_model("nl1")
    start = float(jnp.abs(nl1(u0) - path).max())
    assert start > 2e-3
    u, tube = refine(u0, nl1, stage.load_jacobian("nl1"), path, tubes=(1e-3,))
    dev = float(jnp.abs(nl1(u) - path).max())
    assert 1e-3 <= tube < start and dev <= 1.01 * tube
