"""Figures for the 2-axis stage experiments (letter 'r'): error curves, deviations, x-y detail.

Every function takes plain arrays with lengths in metres, plots them in micrometres (the x-y
plots in millimetres), and writes a 150 dpi PNG atomically: the figure is saved to a temporary
file beside ``path`` and then moved over it with ``os.replace``, so a reader never sees a
half-written file. Figures are built with ``matplotlib.figure.Figure`` directly: no pyplot, no
backend switch. matplotlib is imported inside the functions, so ``import jaxilc.plots`` is cheap.
"""

from __future__ import annotations

import pathlib

import numpy as np

from jaxilc._files import atomic_write

_DPI = 150
_BAND_KEYS = ("median", "lo", "hi")


def _array(name, value, shape=None, finite=True):
    """``value`` as a float array; ``shape`` may hold ``None`` for a free (but shared) size."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric array ({exc})") from None
    if a.size == 0:
        raise ValueError(f"{name}: is empty")
    if shape is not None and (
        a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape))
    ):
        want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {a.shape}")
    if finite and not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or inf")
    return a


def _curves(name, curves):
    """Check a non-empty dict of label -> value; returns its items as a list."""
    if not isinstance(curves, dict) or not curves:
        raise ValueError(f"{name}: expected a non-empty dict of label -> data")
    return list(curves.items())


def _bands(name, curves, length=None):
    """Check label -> {"median", "lo", "hi"} (1-D, equal lengths, lo <= hi)."""
    out = {}
    for label, d in _curves(name, curves):
        if not isinstance(d, dict) or set(_BAND_KEYS) - set(d):
            raise ValueError(f"{name}[{label!r}]: expected a dict with keys {_BAND_KEYS}")
        med = _array(f"{name}[{label!r}]['median']", d["median"], (length,))
        lo, hi = (_array(f"{name}[{label!r}][{k!r}]", d[k], med.shape) for k in ("lo", "hi"))
        if np.any(lo > hi):
            raise ValueError(f"{name}[{label!r}]: 'lo' exceeds 'hi'")
        out[label] = (med, lo, hi)
    return out


def _um(a):
    """Metres to micrometres."""
    return 1e6 * np.asarray(a)


def _figure(figsize, nrows=1, ncols=1, **kw):
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=_DPI)
    return fig, fig.subplots(nrows, ncols, squeeze=False, **kw).ravel()


def _save(fig, path):
    """Lay out ``fig`` and write it to ``path`` via a temporary file and ``os.replace``."""
    path = pathlib.Path(path)
    fig.tight_layout()
    with atomic_write(path) as f:
        fig.savefig(f, format="png", dpi=_DPI)
    return path


_STYLES = (("-", "o"), ("--", "s"), (":", "^"), ("-.", "D"))
"""Line style and marker per curve, so curves that lie on top of each other stay apart."""


def _plot_bands(ax, bands, x=None, start=0):
    """Median lines (each its own colour, line style and marker) and a lo-hi band of the same
    colour, from index ``start``; x defaults to 0, 1, ..."""
    for i, (label, (med, lo, hi)) in enumerate(bands.items()):
        xs = (np.arange(med.size) if x is None else x)[start:]
        style, marker = _STYLES[i % len(_STYLES)]
        (line,) = ax.plot(xs, _um(med[start:]), linestyle=style, marker=marker, markersize=3, label=label)
        ax.fill_between(xs, _um(lo[start:]), _um(hi[start:]), color=line.get_color(), alpha=0.2, linewidth=0)


def settled_from(curves, factor: float = 2.0) -> int:
    """The first iteration ``k >= 1`` from which every curve stays within ``factor`` times
    its final value: where a linear axis shows the converged values (1 if none settles)."""
    k = 1
    for v in curves:
        v = np.asarray(v)
        above = np.nonzero(v > factor * v[-1])[0]
        k = max(k, int(above[-1]) + 1 if above.size else 1)
    return int(min(k, max(len(np.asarray(v)) for v in curves) - 1))


def _finish(ax, xlabel, ylabel, log=False):
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if log:
        ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()


def error_vs_iteration(path, curves, *, title):
    """Median rms error per iteration with a shaded lo-hi band, one curve per label.

    ``curves``: label -> {"median", "lo", "hi"}, each (K+1,) in metres; iteration 0 is the
    initial input. Two panels in µm: every iteration on a log axis, and the settled
    iterations (:func:`settled_from`) on a linear one, where gaps between converged curves
    and the noise bands show; each curve has its own colour, line style and marker.
    """
    from matplotlib.ticker import MaxNLocator

    bands = _bands("curves", curves)
    start = settled_from([med for med, _, _ in bands.values()])
    fig, axes = _figure((12, 4.5), 1, 2)
    for ax, first, log in ((axes[0], 0, True), (axes[1], start, False)):
        _plot_bands(ax, bands, start=first)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        _finish(ax, "iteration", "rms error (µm)", log=log)
    axes[0].set_title("every iteration (log)")
    axes[1].set_title(f"from iteration {start} (linear)")
    fig.suptitle(title)
    return _save(fig, path)


def deviation_vs_time(path, t, before, after, *, title, after_label="after 20 iterations"):
    """Output error y - target of the x and y axes over time, before and after ILC.

    ``t``: (N,) seconds; ``before``, ``after``: (N, 2) errors in metres. Two stacked panels.
    """
    t = _array("t", t, (None,))
    before = _array("before", before, (t.size, 2))
    after = _array("after", after, (t.size, 2))
    fig, axes = _figure((8, 5.5), 2, 1, sharex=True)
    for j, (ax, axis) in enumerate(zip(axes, "xy")):
        ax.plot(t, _um(before[:, j]), linewidth=1, label="before ILC")
        ax.plot(t, _um(after[:, j]), linewidth=1, label=after_label)
        _finish(ax, "time (s)" if j == 1 else "", f"{axis} error (µm)")
    fig.suptitle(title)
    return _save(fig, path)


def _offsets(target, band):
    """The target path offset by ±band along its local normal (central differences).

    Repeated points are dropped first; a path whose ends coincide is treated as closed. At sharp
    corners the offset lines overshoot or cross: they are a guide to the eye, not a buffer.
    """
    keep = np.r_[True, np.any(np.diff(target, axis=0) != 0, axis=1)]
    p = target[keep]
    if len(p) < 2:
        raise ValueError("target: needs at least two distinct points")
    closed = len(p) > 2 and np.allclose(p[0], p[-1], rtol=0, atol=1e-12)
    if closed:
        p = p[:-1]
        tangent = np.roll(p, -1, axis=0) - np.roll(p, 1, axis=0)
    else:
        tangent = np.gradient(p, axis=0)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    ends = (lambda a: np.vstack([a, a[:1]])) if closed else (lambda a: a)
    return ends(p + band * normal), ends(p - band * normal)


def xy_detail(path, target, trajectories, *, band=20e-6, title, zoom=None, dt=None):
    r"""Target path, a ±band guide and trajectories in the x-y plane (mm), whole and in
    detail, and each trajectory's error norm :math:`\|y_k - \xi_k\|` per sample (µm, log,
    with the band's width as a line).

    ``target``: (N, 2) metres; ``trajectories``: label -> (N, 2) metres. ``zoom``:
    (x_center, y_center, half_width) in metres for the detail; by default ±0.1 mm around the
    target point where the last trajectory deviates most (a corner, on the letter), widened
    to 1.25 times that deviation where it is larger, so the trajectory stays in view. ``dt``:
    sample time in seconds for the error panel's axis (samples if ``None``).
    """
    from matplotlib.patches import Rectangle

    target = _array("target", target, (None, 2))
    trajs = {
        label: _array(f"trajectories[{label!r}]", xy, target.shape)
        for label, xy in _curves("trajectories", trajectories)
    }
    band = float(_array("band", band, ()))
    if band <= 0:
        raise ValueError(f"band: must be positive, got {band}")
    errors = {label: np.linalg.norm(xy - target, axis=1) for label, xy in trajs.items()}
    if zoom is None:
        last = list(errors.values())[-1]
        worst = int(np.argmax(last))
        zoom = (*target[worst], max(1e-4, 1.25 * float(last[worst])))
    xc, yc, half = _array("zoom", zoom, (3,))
    if half <= 0:
        raise ValueError(f"zoom: half_width must be positive, got {half}")
    if dt is not None and not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: must be positive, got {dt}")
    upper, lower = _offsets(target, band)

    fig, axes = _figure((18, 6), 1, 3)
    for ax in axes[:2]:
        ax.plot(*(1e3 * target.T), color="black", linewidth=0.8, label="target")
        ax.plot(
            *(1e3 * upper.T), "--", color="grey", linewidth=0.8, label=f"±{band * 1e6:g} µm band"
        )
        ax.plot(*(1e3 * lower.T), "--", color="grey", linewidth=0.8)
        for i, (label, xy) in enumerate(trajs.items()):
            ax.plot(*(1e3 * xy.T), linestyle=_STYLES[i % len(_STYLES)][0], linewidth=1, label=label)
        ax.set_aspect("equal", adjustable="datalim" if ax is axes[0] else "box")
    axes[0].add_patch(
        Rectangle(
            (1e3 * (xc - half), 1e3 * (yc - half)),
            2e3 * half,
            2e3 * half,
            fill=False,
            edgecolor="red",
            linewidth=0.8,
            label="detail",
        )
    )
    axes[1].set_xlim(1e3 * (xc - half), 1e3 * (xc + half))
    axes[1].set_ylim(1e3 * (yc - half), 1e3 * (yc + half))
    for ax, name in zip(axes, ("whole path", f"detail, ±{half * 1e3:.2g} mm")):
        _finish(ax, "x (mm)", "y (mm)")
        ax.set_title(name)
    axes[1].get_legend().remove()
    x = np.arange(target.shape[0]) * (1.0 if dt is None else dt)
    for i, (label, e) in enumerate(errors.items()):
        rms = float(np.sqrt(np.mean(e**2)))
        axes[2].plot(x, _um(e), linestyle=_STYLES[i % len(_STYLES)][0], linewidth=1,
                     label=f"{label} (rms {rms * 1e6:.1f} µm)")
    axes[2].axhline(band * 1e6, color="grey", linestyle="--", linewidth=0.8, label=f"{band * 1e6:g} µm")
    _finish(axes[2], "sample" if dt is None else "time (s)", "error norm ‖y − ξ‖ (µm)", log=True)
    axes[2].set_title("error norm per sample")
    fig.suptitle(title)
    return _save(fig, path)


def model_errors_along(path, panels, *, title):
    """σ of models' prediction errors on the inputs a run applied, per iteration: one panel
    per run, one curve (median with a lo-hi band over realizations) per (model, reference).

    ``panels``: run label -> {curve label -> {"median", "lo", "hi"}}, each (K+1,) in metres.
    """
    from matplotlib.ticker import MaxNLocator

    items = _curves("panels", panels)
    fig, axes = _figure((6 * len(items), 4.5), 1, len(items), sharey=True)
    for ax, (run, curves) in zip(axes, items):
        _plot_bands(ax, _bands(f"panels[{run!r}]", curves))
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        _finish(ax, "iteration", "σ of the prediction error (µm)", log=True)
        ax.set_title(run)
    fig.suptitle(title)
    return _save(fig, path)


def normalised_vs_iteration(path, curves, *, title):
    """rms error normalised by its iteration-0 value, one curve per label (e.g. "c = 0.2").

    ``curves``: label -> (K+1,) dimensionless arrays. Every iteration on a log axis, the
    settled ones on a linear axis.
    """
    from matplotlib.ticker import MaxNLocator

    items = [
        (label, _array(f"curves[{label!r}]", v, (None,))) for label, v in _curves("curves", curves)
    ]
    start = settled_from([v for _, v in items])
    fig, axes = _figure((12, 4.5), 1, 2)
    for ax, first, log in ((axes[0], 0, True), (axes[1], start, False)):
        for i, (label, v) in enumerate(items):
            style, marker = _STYLES[i % len(_STYLES)]
            ax.plot(np.arange(v.size)[first:], v[first:], linestyle=style, marker=marker, markersize=3,
                    label=label)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        _finish(ax, "iteration", "rms / rms at iteration 0", log=log)
    axes[0].set_title("every iteration (log)")
    axes[1].set_title(f"from iteration {start} (linear)")
    fig.suptitle(title)
    return _save(fig, path)


def rms_vs_c(path, c, at, *, title):
    """rms error (median with lo-hi band) against the step-size exponent c.

    ``c``: (C,) exponents; ``at``: label -> {"median", "lo", "hi"}, each (C,) in metres, e.g.
    "after 10 iterations". Points are drawn in increasing c, on a linear axis.
    """
    c = _array("c", c, (None,))
    bands = _bands("at", at, c.size)
    order = np.argsort(c)
    fig, (ax,) = _figure((7, 4.5))
    _plot_bands(ax, {k: tuple(a[order] for a in v) for k, v in bands.items()}, c[order])
    _finish(ax, "step-size exponent c (η_k = η0 k^-c)", "rms error (µm)")
    ax.set_title(title)
    return _save(fig, path)


def convergence_gain(path, frequency_hz, gains, *, title):
    r"""The frequency-domain convergence condition, Bode-style: per label the gain
    :math:`\bar\sigma(Q(1 - LG))` against frequency (log-log), with the line at 1 below which
    the error contracts at that frequency (:func:`jaxilc.frequency_condition`).

    ``frequency_hz``: ``(F,)``; ``gains``: label -> ``(F,)`` positive arrays.
    """
    f = _array("frequency_hz", frequency_hz, (None,))
    items = [(label, _array(f"gains[{label!r}]", v, (f.size,))) for label, v in _curves("gains", gains)]
    fig, (ax,) = _figure((7, 4.5))
    keep = f > 0  # a log axis has no 0 Hz
    for label, v in items:
        ax.loglog(f[keep], v[keep], label=label)
    ax.axhline(1.0, color="k", linewidth=0.8, linestyle="--")
    _finish(ax, "frequency (Hz)", "|Q (1 - L G)|")
    ax.set_title(title)
    return _save(fig, path)


def tuning_history(path, train, held_out, *, references=None, title, ylabel="objective (µm)"):
    """The tuning objective per step (:func:`jaxilc.tune`): on the training realizations
    and on the held-out ones, in metres (plotted in µm), with optional horizontal
    ``references`` (label -> value in metres, e.g. the held-out objective of a baseline)."""
    train = _array("train", train, (None,), finite=False)
    held_out = _array("held_out", held_out, train.shape, finite=False)
    refs = [(label, float(_array(f"references[{label!r}]", v, ()))) for label, v in (references or {}).items()]
    fig, (ax,) = _figure((7, 4.5))
    steps = np.arange(train.size)
    ax.plot(steps, _um(train), marker="o", markersize=3, label="training realizations")
    ax.plot(steps, _um(held_out), marker="s", markersize=3, label="held-out realizations")
    for (label, value), style in zip(refs, ("--", ":", "-.")):
        ax.axhline(_um(value), color="k", linestyle=style, linewidth=1.0, label=label)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    _finish(ax, "tuning step", ylabel)
    ax.set_title(title)
    return _save(fig, path)


def robust_constraints(path, curves, *, tube, title):
    """Three panels against the trial: rms (median with 5–95 % band), the largest excursion
    beyond the tube over the members (> 0: outside) and the share of members outside.

    ``curves``: label -> ``(rms, excursion)``, each ``(R, K+1)`` in metres (members by trials);
    ``tube``: the tube's half-width in metres (drawn on the excursion panel for scale).
    """
    items = _curves("curves", curves)
    fig, (a_rms, a_ex, a_out) = _figure((13, 4), 1, 3)
    for i, (label, (rms, ex)) in enumerate(items):
        rms = _array(f"curves[{label!r}] rms", rms, (None, None))
        ex = _array(f"curves[{label!r}] excursion", ex, rms.shape)
        style, marker = _STYLES[i % len(_STYLES)]
        k = np.arange(rms.shape[1])
        lo, med, hi = np.quantile(rms, [0.05, 0.5, 0.95], axis=0)
        (line,) = a_rms.plot(k, _um(med), linestyle=style, marker=marker, markersize=3, label=label)
        a_rms.fill_between(k, _um(lo), _um(hi), color=line.get_color(), alpha=0.2, linewidth=0)
        a_ex.plot(k, _um(ex.max(axis=0)), linestyle=style, marker=marker, markersize=3, label=label)
        a_out.plot(k, 100 * (ex > 0).mean(axis=0), linestyle=style, marker=marker, markersize=3, label=label)
    a_ex.axhline(0.0, color="k", linewidth=0.8)
    a_ex.axhline(-_um(tube), color="k", linewidth=0.8, linestyle=":", label="the tube's half-width (inside)")
    _finish(a_rms, "trial", "rms error (µm)", log=True)
    _finish(a_ex, "trial", "largest excursion beyond the tube (µm)")
    _finish(a_out, "trial", "members outside the tube (%)")
    a_rms.set_title(title)
    return _save(fig, path)
