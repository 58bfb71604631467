"""jaxilc.plots: every figure writes a real PNG atomically and rejects bad input by name."""

import numpy as np
import pytest

from jaxilc import plots

K = 10
N = 200


def band(scale=1e-5, k=K, seed=0):
    rng = np.random.default_rng(seed)
    med = scale * np.exp(-0.3 * np.arange(k + 1)) * (1 + 0.1 * rng.random(k + 1))
    return {"median": med, "lo": 0.7 * med, "hi": 1.4 * med}


def letter():
    """A closed rounded path in metres (about 10 mm across), first point repeated at the end."""
    s = np.linspace(0, 2 * np.pi, N)
    return 5e-3 * np.stack([np.cos(s) + 0.2 * np.cos(3 * s), np.sin(s)], 1)


def check_png(path, returned):
    assert returned == path
    data = path.read_bytes()
    assert data[:4] == b"\x89PNG"
    assert len(data) > 5000
    assert not list(path.parent.glob("*.tmp"))


def make_all(tmp_path):
    """(name, call) pairs: each call writes one figure to tmp_path / name."""
    t = np.linspace(0, 2, N)
    target = letter()
    dev = 1e-5 * np.stack([np.sin(7 * t), np.cos(5 * t)], 1)
    four = {
        f"{d}, {i}": band(seed=j)
        for j, (d, i) in enumerate(
            [(d, i) for d in ("LM", "NL1") for i in ("time-optimal", "refined")]
        )
    }
    c = np.array([0.0, 0.2, 0.5, 0.8, 1.0])
    return [
        ("err.png", lambda p: plots.error_vs_iteration(p, four, title="derivatives")),
        ("dev.png", lambda p: plots.deviation_vs_time(p, t, dev, 0.05 * dev, title="deviation")),
        (
            "xy.png",
            lambda p: plots.xy_detail(
                p,
                target,
                {"initial (LM)": target + 3 * dev, "after 20 iterations, LM": target + dev},
                title="letter r",
            ),
        ),
        (
            "norm.png",
            lambda p: plots.normalised_vs_iteration(
                p, {f"c = {ci}": np.exp(-ci * np.arange(K + 1)) for ci in (0.2, 0.5)}, title="c"
            ),
        ),
        (
            "c.png",
            lambda p: plots.rms_vs_c(
                p,
                c,
                {
                    "after 10 iterations": band(k=len(c) - 1),
                    "after 50 iterations": band(1e-6, k=len(c) - 1),
                },
                title="rms vs c",
            ),
        ),
        (
            "bode.png",
            lambda p: plots.convergence_gain(
                p, np.linspace(0, 200, 64), {"design": np.linspace(0.2, 1.5, 64)}, title="condition"),
        ),
    ]


@pytest.mark.parametrize("index", range(6))
def test_writes_png_atomically_and_replaces(tmp_path, index):
    name, call = make_all(tmp_path)[index]
    path = tmp_path / name
    check_png(path, call(path))
    path.write_bytes(b"old")
    check_png(path, call(str(path)))  # a str path works and the old file is replaced
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]


def test_xy_detail_explicit_zoom_and_open_path(tmp_path):
    target = letter()[: N // 2]
    traj = {"after": target + 5e-6}
    path = plots.xy_detail(
        tmp_path / "z.png",
        target,
        traj,
        band=1e-5,
        title="open",
        zoom=(target[10, 0], target[10, 1], 5e-4),
    )
    check_png(tmp_path / "z.png", path)


def test_bad_input_names_the_argument(tmp_path):
    p = tmp_path / "bad.png"
    t = np.linspace(0, 1, 20)
    e = np.zeros((20, 2))
    cases = [
        (lambda: plots.error_vs_iteration(p, {}, title=""), "curves"),
        (
            lambda: plots.error_vs_iteration(
                p, {"a": {"median": [1.0, 2.0], "lo": [1.0], "hi": [2.0, 3.0]}}, title=""
            ),
            "curves",
        ),
        (lambda: plots.error_vs_iteration(p, {"a": {"median": [1.0]}}, title=""), "curves"),
        (
            lambda: plots.error_vs_iteration(
                p, {"a": {"median": [1.0, np.nan], "lo": [1.0, 1.0], "hi": [2.0, 3.0]}}, title=""
            ),
            "median",
        ),
        (lambda: plots.deviation_vs_time(p, t, e[:19], e, title=""), "before"),
        (lambda: plots.deviation_vs_time(p, t, e, e[:, :1], title=""), "after"),
        (lambda: plots.deviation_vs_time(p, [], e, e, title=""), "t"),
        (lambda: plots.xy_detail(p, letter(), {}, title=""), "trajectories"),
        (lambda: plots.xy_detail(p, letter(), {"a": letter()[:-1]}, title=""), "trajectories"),
        (lambda: plots.xy_detail(p, letter(), {"a": letter()}, band=-1.0, title=""), "band"),
        (lambda: plots.xy_detail(p, np.full((N, 2), np.nan), {"a": letter()}, title=""), "target"),
        (lambda: plots.xy_detail(p, letter(), {"a": letter()}, zoom=(0, 0), title=""), "zoom"),
        (lambda: plots.normalised_vs_iteration(p, {}, title=""), "curves"),
        (lambda: plots.normalised_vs_iteration(p, {"c = 1": [1.0, np.inf]}, title=""), "curves"),
        (lambda: plots.rms_vs_c(p, [0.1, 0.5], {"a": band(k=2)}, title=""), "at"),
        (lambda: plots.rms_vs_c(p, [0.1, np.nan], {"a": band(k=1)}, title=""), "c"),
    ]
    for call, name in cases:
        with pytest.raises(ValueError, match=name):
            call()
    assert not list(tmp_path.iterdir())


def test_the_linear_panel_starts_where_every_curve_has_settled():
    k = np.arange(11)
    assert plots.settled_from([1 + 10 * 0.5**k]) == 4  # 1 + 10/2^4 = 1.6 < 2, 1 + 10/8 = 2.25 > 2
    assert plots.settled_from([1 + 10 * 0.5**k, 1 + 0.5**k]) == 4  # the slowest decides
    assert plots.settled_from([np.ones(11)]) == 1  # settled at once: still from 1 (0 is the start)
    assert plots.settled_from([10.0 ** -k]) == 10  # never settles: the last iteration
