"""The case study's three models, LM, NL1 and NL2: training, shipped weights, loading, σ.

- **LM**: a lifted linear model ``y = G u + c`` (causal impulse response over the whole
  trial, 314 lags), least squares on the training set.
- **NL1**, **NL2**: standalone networks ``y = u + MLP(window)``, a
  :class:`~jaxilc.models.WindowedMLP` (LeakyReLU) over 80 samples (200 ms) and 200 samples
  (500 ms) of input history: the MLP predicts the tracking error ``y − u`` from the input
  alone (LM plays no part), trained with Adam and early stopping on the validation set.

Training and validation data come from the families of :mod:`jaxilc.stage._data` not in
:data:`~jaxilc.stage._data.HELD_OUT`; :func:`sigma_table` reports σ on fresh trajectories
of every family, the held-out ones included.

Each stage of :data:`~jaxilc.stage.STAGES` has its own three models, trained the same way on
its own data; the weights live in ``jaxilc/stage/weights/<stage>/*.npz`` (``jaxilc train
[--stage NAME]`` or ``python -m jaxilc.stage.train`` regenerates them from the seeded data);
nothing trains at import or run time.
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
from jaxilc.stage._stages import plant, weights_dir

MODELS = ("lm", "nl1", "nl2")
WINDOWS = {"nl1": 80, "nl2": 200}  #: input-history window of each NL model, samples
_FORMAT = 1
_REGENERATE = "regenerate the shipped weights with `jaxilc train [--stage NAME]` (or `python -m jaxilc.stage.train`)"


class TrainingSettings(NamedTuple):
    """Everything that fixes the trained weights: data seed and sizes, optimiser settings."""

    seed: int = 0
    sizes: tuple = (120, 20, 20)  #: train / validation / test trajectories per family
    hidden: tuple = (128, 128)
    epochs: int = 150
    learning_rate: float = 3e-3  #: start of a cosine decay over the epochs
    batch_size: int = 8
    patience: int = 30
    families: tuple = (*_data.TRAINED, *_data.COVERAGE)  #: the families of the training and validation sets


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
def _tracks(u):
    """The part of NL1/NL2 that is not learned: the stage goes where it is told, ``y = u``."""
    return u


def _tracks_jacobian(u):
    return jnp.eye(u.size, dtype=u.dtype)


@functools.cache
def _load(name: str, directory: Path):
    if name == "lm":
        return checked_plant(read_lm(directory / "lm.npz"), "linear model LM")
    mlp = read_mlp(directory / f"{name}.npz")
    if mlp.window != WINDOWS[name]:
        raise ValueError(f"model weights {directory / name}.npz have window {mlp.window}, not {WINDOWS[name]}: {_REGENERATE}")
    return checked_plant(as_plant(mlp, base=_tracks), f"nonlinear model {name.upper()} ({mlp.window}-sample window)")


def _folder(directory, stage: str) -> Path:
    return Path(directory) if directory is not None else weights_dir(stage)


def load_model(name: str, directory: str | Path | None = None, *, stage: str = "precision"):
    """The trained model ``name`` (``"lm"``, ``"nl1"`` or ``"nl2"``) of ``stage`` (one of
    :data:`~jaxilc.stage.STAGES`) as a pure function ``u (N, 2) -> y (N, 2)`` in metres,
    from the shipped weights (or those in ``directory``)."""
    return _load(_check_name(name), _folder(directory, stage))


@functools.cache
def _jacobian(name: str, directory: Path):
    if name == "lm":
        return read_lm(directory / "lm.npz").jacobian
    _load(name, directory)  # the window check
    return windowed_jacobian(read_mlp(directory / f"{name}.npz"), base=_tracks, base_jacobian=_tracks_jacobian)


def load_jacobian(name: str, directory: str | Path | None = None, *, stage: str = "precision"):
    """The exact Jacobian ``u -> F (2N, 2N)`` of :func:`load_model` ``(name, directory,
    stage=stage)``, for ``jaxilc.SQPILC(..., jacobian=...)``: for NL1/NL2 it is built from the
    MLP's per-sample window derivatives (:func:`jaxilc.models.windowed_jacobian`), hundreds
    of times cheaper than ``jax.jacfwd`` over the whole trajectory."""
    return _jacobian(_check_name(name), _folder(directory, stage))


def load_mlp(name: str, directory: str | Path | None = None, *, stage: str = "precision") -> WindowedMLP:
    """The NNX module behind NL1 or NL2 (its prediction of the tracking error ``y − u``)."""
    if name not in WINDOWS:
        raise ValueError(f"name must be one of {tuple(WINDOWS)}, got {name!r}")
    return read_mlp(_folder(directory, stage) / f"{name}.npz")


def held_out_set(family: str, settings: TrainingSettings = DEFAULT_TRAINING, stage: str = "precision") -> _data.Dataset:
    """Fresh trajectories of ``family`` (acceleration ≤ 3 m/s², a seed no training set uses)
    and ``stage``'s noiseless outputs."""
    return _data.split("test", settings.seed, settings.sizes[2], families=(family,), noise_std=0.0, plant=plant(stage))


def sigma_table(directory: str | Path | None = None, settings: TrainingSettings = DEFAULT_TRAINING, *,
                stage: str = "precision", families: tuple = _data.FAMILIES) -> dict:
    """σ, the standard deviation of each model's prediction error against ``stage``'s machine
    (for ``"precision"``, the simulator), in micrometres, per family of references in
    ``families`` (any of :data:`~jaxilc.stage._data.FAMILIES` and
    :data:`~jaxilc.stage._data.COVERAGE`): ``{"lm": {"band_limited": …, …}, "nl1": …,
    "nl2": …}``, each on fresh trajectories (a seed no training set uses). Each model also
    has ``"trained"`` and ``"held_out"``: σ pooled over the families of ``settings.families``
    and over those of :data:`~jaxilc.stage._data.HELD_OUT` (never trained on). The models are
    ``stage``'s shipped ones, or those in ``directory``."""
    pools = {"trained": settings.families, "held_out": _data.HELD_OUT}
    sets = {f: held_out_set(f, settings, stage) for f in dict.fromkeys((*families, *pools["trained"], *pools["held_out"]))}
    table = {}
    for name in MODELS:
        model = jax.jit(jax.vmap(load_model(name, directory, stage=stage)))
        errors = {f: np.asarray(model(u) - y) for f, (u, y) in sets.items()}
        row = {f: float(np.std(errors[f])) * 1e6 for f in families}
        for label, pool in pools.items():
            row[label] = float(np.std(np.concatenate([errors[f] for f in pool]))) * 1e6
        table[name] = row
    return table


PAIRS_ALONG = (("lm", "stage"), ("nl1", "stage"), ("nl2", "stage"), ("lm", "nl2"), ("nl1", "nl2"))
"""The (model, reference) pairs of :func:`errors_along`: each model against the stage's
machine, and the derivative models against NL2, the study's machine."""


def errors_along(u, directory: str | Path | None = None, *, stage: str = "precision") -> dict:
    r"""σ of each model's prediction error on the inputs ``u`` ``(..., N, 2)`` that a study
    applied (e.g. ``result.u``, every iterate of every realization): for each pair
    ``(model, reference)`` of :data:`PAIRS_ALONG`, the standard deviation over samples and
    axes of ``model(u) − reference(u)`` per input, in micrometres, shaped like ``u``'s
    leading axes (``"stage"`` is ``stage``'s noise-free machine, for ``"precision"`` the
    simulator). The σ of :func:`sigma_table` is the same statistic on identification-like
    trajectories; this one is on the study's own inputs, where the derivatives are used."""
    u = jnp.asarray(u)
    flat = u.reshape(-1, *u.shape[-2:])
    outputs = {name: jax.jit(jax.vmap(load_model(name, directory, stage=stage)))(flat) for name in MODELS}
    outputs["stage"] = jax.jit(jax.vmap(plant(stage)))(flat)
    return {f"{a} - {b}": np.asarray(jnp.std(outputs[a] - outputs[b], axis=(1, 2))).reshape(u.shape[:-2]) * 1e6
            for a, b in PAIRS_ALONG}


def train_models(directory: str | Path | None = None, settings: TrainingSettings = DEFAULT_TRAINING,
                 progress: bool = True, *, stage: str = "precision", names: tuple = MODELS) -> dict:
    """Fit LM and train NL1 and NL2 (those of them in ``names``) from the seeded data of the
    families in ``settings.families``, measured on ``stage``'s machine; write their weights to
    ``directory`` (default: ``stage``'s shipped ones). Returns per-model training
    information."""
    for name in names:
        _check_name(name)
    directory = _folder(directory, stage)
    data = _data.splits(settings.seed, settings.sizes, families=settings.families, plant=plant(stage))
    train_set, validation = data["train"], data["validation"]
    info = {}
    if "lm" in names:
        lm = fit_lifted_linear(train_set.u, train_set.y)
        save_lm(directory / "lm.npz", lm)
        info["lm"] = {"lags": int(lm.H.shape[0])}
    count = train_set.u.shape[0]
    steps = settings.epochs * -(-count // settings.batch_size)
    for name, window in ((n, w) for n, w in WINDOWS.items() if n in names):
        if progress:
            print(f"{name.upper()}: {window}-sample window, standalone (y = u + MLP)")
        model = WindowedMLP(window, hidden=settings.hidden, output_scale=1e-3, rngs=nnx.Rngs(settings.seed))
        schedule = optax.cosine_decay_schedule(settings.learning_rate, steps)
        report = fit(model, train_set, validation, base=_tracks, epochs=settings.epochs, learning_rate=schedule,
                     batch_size=settings.batch_size, patience=settings.patience, seed=settings.seed,
                     progress=progress)
        info[name] = {"epochs_run": len(report.train), "best_epoch": report.best_epoch,
                      "validation_rms_um": float(np.sqrt(report.validation[report.best_epoch])) * 1e6}
        save_mlp(directory / f"{name}.npz", model, settings.hidden, {**info[name], "settings": settings._asdict()})
    _load.cache_clear()
    _jacobian.cache_clear()
    return info
