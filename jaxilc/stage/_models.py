"""The case study's three models, LM, NL1 and NL2: training, shipped weights, loading, σ.

- **LM**: a lifted linear model ``y = G u + c`` (causal impulse response over the whole
  trial, 314 lags), least squares on the training set.
- **NL1**, **NL2**: ``y = LM(u) + MLP(window)``, a :class:`~jaxilc.models.WindowedMLP`
  (LeakyReLU, 64-64) over 80 samples (200 ms) and 200 samples (500 ms) of input history, a
  residual on top of LM, trained with Adam and early stopping on the validation set.

The weights live in ``jaxilc/stage/weights/*.npz`` (``python -m jaxilc.stage.train`` or
``jaxilc train`` regenerates them from the seeded data); nothing trains at import or run time.
"""

from __future__ import annotations

import functools
import json
import zipfile
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from jaxilc._files import atomic_write
from jaxilc.models import (
    LiftedLinear,
    WindowedMLP,
    as_plant,
    fit,
    fit_lifted_linear,
    windowed_jacobian,
)
from jaxilc.stage import _data
from jaxilc.stage._simulator import checked_plant

WEIGHTS_DIR = Path(__file__).parent / "weights"
MODELS = ("lm", "nl1", "nl2")
WINDOWS = {"nl1": 80, "nl2": 200}  #: input-history window of each NL model, samples
_FORMAT = 1
_REGENERATE = "regenerate the shipped weights with `jaxilc train` (or `python -m jaxilc.stage.train`)"


class TrainingSettings(NamedTuple):
    """Everything that fixes the trained weights: data seed and sizes, optimiser settings."""

    seed: int = 0
    sizes: tuple = (480, 80, 80)  #: train / validation / test trajectories
    hidden: tuple = (64, 64)
    epochs: int = 300
    learning_rate: float = 3e-3  #: start of a cosine decay over the epochs
    batch_size: int = 8
    patience: int = 60


DEFAULT_TRAINING = TrainingSettings()  #: the settings the shipped weights were trained with


def _check_name(name) -> str:
    if name not in MODELS:
        raise ValueError(f"model name must be one of {MODELS}, got {name!r}")
    return name


# -- files -------------------------------------------------------------------------------
def _write_npz(path: Path, meta: dict, arrays: dict) -> None:
    """Write ``meta`` (as JSON) and ``arrays`` to ``path`` atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as f:
        np.savez(f, meta=np.array(json.dumps(meta)), **arrays)


def _read_npz(path: Path, kind: str) -> tuple[dict, dict]:
    if not path.is_file():
        raise FileNotFoundError(f"model weights {path} are missing: {_REGENERATE}")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: np.asarray(data[k]) for k in data.files}
        meta = json.loads(str(arrays.pop("meta")))
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as err:
        raise ValueError(f"model weights {path} are corrupt ({err}): {_REGENERATE}") from err
    if meta.get("format") != _FORMAT or meta.get("kind") != kind:
        raise ValueError(f"model weights {path} are not {kind} weights of format {_FORMAT}: {_REGENERATE}")
    for key, value in arrays.items():
        if not np.all(np.isfinite(value)):
            raise ValueError(f"model weights {path} are corrupt (non-finite {key}): {_REGENERATE}")
    return meta, arrays


def _param_leaves(model: nnx.Module) -> dict[str, jax.Array]:
    flat, _ = jax.tree_util.tree_flatten_with_path(nnx.state(model))
    return {jax.tree_util.keystr(path): leaf for path, leaf in flat}


def save_lm(path: Path, lm: LiftedLinear) -> None:
    _write_npz(path, {"format": _FORMAT, "kind": "lifted_linear"}, {"H": np.asarray(lm.H), "c": np.asarray(lm.c)})


def read_lm(path: Path) -> LiftedLinear:
    _, arrays = _read_npz(path, "lifted_linear")
    if set(arrays) != {"H", "c"} or arrays["H"].ndim != 3 or arrays["c"].shape != arrays["H"].shape[1:2]:
        raise ValueError(f"model weights {path} are corrupt (unexpected arrays): {_REGENERATE}")
    return LiftedLinear(jnp.asarray(arrays["H"]), jnp.asarray(arrays["c"]))


def save_mlp(path: Path, model: WindowedMLP, hidden, info: dict) -> None:
    meta = {"format": _FORMAT, "kind": "windowed_mlp", "window": model.window, "hidden": list(hidden),
            "input_scale": model.input_scale, "output_scale": model.output_scale, **info}
    _write_npz(path, meta, {k: np.asarray(v) for k, v in _param_leaves(model).items()})


def read_mlp(path: Path) -> WindowedMLP:
    meta, arrays = _read_npz(path, "windowed_mlp")
    try:
        model = WindowedMLP(int(meta["window"]), hidden=tuple(meta["hidden"]), input_scale=meta["input_scale"],
                            output_scale=meta["output_scale"], rngs=nnx.Rngs(0))
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"model weights {path} are corrupt (bad settings: {err}): {_REGENERATE}") from err
    state = nnx.state(model)
    flat, treedef = jax.tree_util.tree_flatten_with_path(state)
    leaves = []
    for key_path, leaf in flat:
        key = jax.tree_util.keystr(key_path)
        if key not in arrays or arrays[key].shape != leaf.shape:
            raise ValueError(f"model weights {path} are corrupt (parameter {key} missing or misshaped): {_REGENERATE}")
        leaves.append(jnp.asarray(arrays[key]))
    if len(leaves) != len(arrays):
        raise ValueError(f"model weights {path} are corrupt (unexpected parameters): {_REGENERATE}")
    nnx.update(model, jax.tree_util.tree_unflatten(treedef, leaves))
    return model


# -- the public pieces --------------------------------------------------------------------
@functools.cache
def _load(name: str, directory: Path):
    lm = read_lm(directory / "lm.npz")
    if name == "lm":
        return checked_plant(lm, "linear model LM")
    mlp = read_mlp(directory / f"{name}.npz")
    if mlp.window != WINDOWS[name]:
        raise ValueError(f"model weights {directory / name}.npz have window {mlp.window}, not {WINDOWS[name]}: {_REGENERATE}")
    return checked_plant(as_plant(mlp, base=lm), f"nonlinear model {name.upper()} ({mlp.window}-sample window)")


def load_model(name: str, directory: str | Path | None = None):
    """The trained model ``name`` (``"lm"``, ``"nl1"`` or ``"nl2"``) as a pure function
    ``u (N, 2) -> y (N, 2)`` in metres, from the shipped weights (or ``directory``)."""
    return _load(_check_name(name), Path(directory) if directory is not None else WEIGHTS_DIR)


@functools.cache
def _jacobian(name: str, directory: Path):
    lm = read_lm(directory / "lm.npz")
    if name == "lm":
        return lm.jacobian
    return windowed_jacobian(read_mlp(directory / f"{name}.npz"), base=lm, base_jacobian=lm.jacobian)


def load_jacobian(name: str, directory: str | Path | None = None):
    """The exact Jacobian ``u -> F (2N, 2N)`` of :func:`load_model` ``(name)``, for
    ``jaxilc.SQPILC(..., jacobian=...)``: for NL1/NL2 it is built from the MLP's per-sample
    window derivatives (:func:`jaxilc.models.windowed_jacobian`), hundreds of times cheaper
    than ``jax.jacfwd`` over the whole trajectory."""
    return _jacobian(_check_name(name), Path(directory) if directory is not None else WEIGHTS_DIR)


def load_mlp(name: str, directory: str | Path | None = None) -> WindowedMLP:
    """The NNX module behind NL1 or NL2 (its residual on top of LM)."""
    if name not in WINDOWS:
        raise ValueError(f"name must be one of {tuple(WINDOWS)}, got {name!r}")
    return read_mlp((Path(directory) if directory is not None else WEIGHTS_DIR) / f"{name}.npz")


def held_out_set(settings: TrainingSettings = DEFAULT_TRAINING) -> _data.Dataset:
    """The held-out trajectories (acceleration ≤ 3 m/s²) and the simulator's noiseless outputs."""
    return _data.split("test", settings.seed, settings.sizes[2], noise_std=0.0)


def sigma_table(directory: str | Path | None = None, settings: TrainingSettings = DEFAULT_TRAINING) -> dict:
    """σ, the standard deviation of each model's prediction error against the simulator on
    the held-out trajectories, in micrometres: ``{"lm": …, "nl1": …, "nl2": …}``."""
    u, y = held_out_set(settings)
    return {name: float(jnp.std(jax.jit(jax.vmap(load_model(name, directory)))(u) - y)) * 1e6 for name in MODELS}


def train_models(directory: str | Path | None = None, settings: TrainingSettings = DEFAULT_TRAINING,
                 progress: bool = True) -> dict:
    """Fit LM and train NL1 and NL2 from the seeded data; write their weights to
    ``directory`` (default: the package's). Returns per-model training information."""
    directory = Path(directory) if directory is not None else WEIGHTS_DIR
    data = _data.splits(settings.seed, settings.sizes)
    train_set, validation = data["train"], data["validation"]
    lm = fit_lifted_linear(train_set.u, train_set.y)
    save_lm(directory / "lm.npz", lm)
    info = {"lm": {"lags": int(lm.H.shape[0])}}
    steps = settings.epochs * -(-settings.sizes[0] // settings.batch_size)
    for name, window in WINDOWS.items():
        if progress:
            print(f"{name.upper()}: {window}-sample window, residual on LM")
        model = WindowedMLP(window, hidden=settings.hidden, rngs=nnx.Rngs(settings.seed))
        schedule = optax.cosine_decay_schedule(settings.learning_rate, steps)
        report = fit(model, train_set, validation, base=lm, epochs=settings.epochs, learning_rate=schedule,
                     batch_size=settings.batch_size, patience=settings.patience, seed=settings.seed,
                     progress=progress)
        info[name] = {"epochs_run": len(report.train), "best_epoch": report.best_epoch,
                      "validation_rms_um": float(np.sqrt(report.validation[report.best_epoch])) * 1e6}
        save_mlp(directory / f"{name}.npz", model, settings.hidden, {**info[name], "settings": settings._asdict()})
    _load.cache_clear()
    _jacobian.cache_clear()
    return info
