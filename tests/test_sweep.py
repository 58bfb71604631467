"""jaxilc.sweep: configurations × realizations in chunks on disk. Against study (a second
path through the loop), bit for bit across chunk sizes, executors (in process, reversed
order, a local Dask cluster) and a SIGKILL mid-way with a resume; bad input refused before
any work."""

import json
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

import jaxilc

# one module-level sweep definition, written to a file too so that a subprocess can run
# exactly the same sweep (its functions then have the same code and the same digest)
SCRIPT = """
import numpy as np
import jaxilc
from jaxilc.demo import servo_plant

DT, N = 0.01, 24
t = np.arange(N) / N
target = 0.002 * np.stack([np.sin(2 * np.pi * t), np.cos(2 * np.pi * t) - 1], 1)
problem = jaxilc.TrackingProblem(target, DT, Qa=1e6, Ra=1e-2, a_max=1.0, j_max=40.0)
model = servo_plant(DT, omega_n=2 * np.pi * 8.0, friction=0.2, v_s=0.01, coupling=0.0)
plant = servo_plant(DT, omega_n=2 * np.pi * 8.0, friction=0.3, v_s=0.01)
policy = jaxilc.SQPILC(problem, model, step_size=jaxilc.power_decay(1.0, 0.5))
params = {"c": lambda p: p.step_size.c}
grid = {"noise_std": [1e-6, 5e-6], "c": [0.2, 0.5, 0.9]}
ARGS = dict(iterations=3, realizations=4, params=params, grid=grid, width=4, progress=False)
"""

NS: dict = {}
exec(compile(SCRIPT, "<sweep script>", "exec"), NS)  # noqa: S102
ARGS = NS["ARGS"]


def _sweep(out, **kw):
    return jaxilc.sweep(NS["policy"], NS["plant"], NS["target"], out, **(ARGS | kw))


def _bits(a, b):
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return _sweep(tmp_path_factory.mktemp("ref") / "sweep", chunk_size=4)


class Reversed:
    """An executor that hands chunks back last first (as a cluster may)."""

    workers = 1

    def check(self):
        pass

    def run(self, fn, shared, tasks):
        for i in reversed(range(len(tasks))):
            yield i, fn(shared, tasks[i])


def test_sweep_agrees_with_study_and_writes_readable_files(reference):
    res = reference
    assert res.configs == [{"noise_std": n, "c": c} for n in (1e-6, 5e-6) for c in (0.2, 0.5, 0.9)]
    assert res.result["rms"].shape == (6, 4, 4) and res.result["status"].shape == (6, 4, 3)
    for n_i, noise in enumerate((1e-6, 5e-6)):
        st = jaxilc.study(NS["policy"], NS["plant"], NS["target"], iterations=3, realizations=4, noise_std=noise,
                          over=(lambda p: p.step_size.c, jnp.array([0.2, 0.5, 0.9])))
        np.testing.assert_allclose(res.result["rms"][3 * n_i:3 * n_i + 3], st.result.rms, rtol=1e-9, atol=0)
        np.testing.assert_array_equal(res.result["status"][3 * n_i:3 * n_i + 3], st.result.status)
    table = np.genfromtxt(res.folder / "summary.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert list(table["c"]) == [0.2, 0.5, 0.9] * 2
    np.testing.assert_array_equal(table["rms_final_median"], res.summary.median[:, -1])
    np.testing.assert_array_equal(table["rms_final_mean"], res.result["rms"][:, :, -1].mean(axis=1))
    again = jaxilc.load_sweep(res.folder)
    assert _bits(again.result, res.result) and again.configs == res.configs
    with np.load(res.folder / "results.npz") as z:
        assert _bits(dict(z), res.result)
    manifest = json.loads((res.folder / "manifest.json").read_text())
    assert manifest["chunks"] == 6 and manifest["chunk_size"] == 4


def test_bits_do_not_depend_on_chunk_size_or_order(reference, tmp_path):
    for i, kw in enumerate([{"chunk_size": 8}, {"chunk_size": 12}, {"chunk_size": 4, "executor": Reversed()}]):
        assert _bits(_sweep(tmp_path / str(i), **kw).result, reference.result), kw


def test_width_one_runs_each_member_unbatched_to_the_same_results(reference, tmp_path):
    res = _sweep(tmp_path / "w1", width=1, chunk_size=4)  # noise_std is batched, c a swept leaf
    for key in ("rms", "step_norm", "eta"):
        np.testing.assert_allclose(res.result[key], reference.result[key], rtol=1e-9, atol=1e-15)
    np.testing.assert_array_equal(res.result["status"], reference.result["status"])
    u0s = {"u0": {"a": NS["target"], "b": 0.9 * NS["target"]}}  # u0 batched
    one, four = (_sweep(tmp_path / f"u{w}", width=w, grid=u0s, params={}) for w in (1, 4))
    np.testing.assert_allclose(one.result["rms"], four.result["rms"], rtol=1e-9, atol=1e-15)


def test_a_killed_sweep_resumes_to_the_same_bits_without_redoing_chunks(reference, tmp_path):
    script = tmp_path / "script.py"
    script.write_text(SCRIPT)
    out = tmp_path / "sweep"
    dying = textwrap.dedent(f"""
        import os, runpy, signal
        import jaxilc
        ns = runpy.run_path({str(script)!r})

        class DiesAfterTwo(jaxilc.executors.InProcess):
            def run(self, fn, shared, tasks):
                for i, result in super().run(fn, shared, tasks):
                    if i == 2:
                        os.kill(os.getpid(), signal.SIGKILL)  # two chunks are on disk
                    yield i, result

        jaxilc.sweep(ns["policy"], ns["plant"], ns["target"], {str(out)!r}, chunk_size=4,
                     executor=DiesAfterTwo(), **ns["ARGS"])
    """)
    proc = subprocess.run([sys.executable, "-c", dying], check=False, capture_output=True, text=True)
    assert proc.returncode == -9, proc.stderr
    done = sorted((out / "chunks").glob("*.npz"))
    assert [p.name for p in done] == ["chunk-000000.npz", "chunk-000001.npz"]
    stamps = [(p.stat().st_ino, p.stat().st_mtime_ns) for p in done]
    with pytest.raises(ValueError, match="4 of 6 chunks are not done"):
        jaxilc.load_sweep(out)

    import runpy

    ns = runpy.run_path(str(script))  # the same definitions as the killed process
    resumed = jaxilc.sweep(ns["policy"], ns["plant"], ns["target"], out, **ns["ARGS"])  # chunk size from the folder
    assert [(p.stat().st_ino, p.stat().st_mtime_ns) for p in done] == stamps  # not computed again
    assert _bits(resumed.result, reference.result)


def test_a_local_dask_cluster_gives_the_same_bits(reference, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) \
            as cluster, distributed.Client(cluster) as client:
        res = _sweep(tmp_path / "dask", chunk_size=4, executor=jaxilc.executors.DaskExecutor(client))
    assert _bits(res.result, reference.result)


def test_policies_plants_and_initial_inputs_are_configurations(tmp_path):
    other = jaxilc.GradientILC(NS["problem"], NS["model"], gain=0.5)
    u_a, u_b = NS["target"], 0.9 * NS["target"]
    common = {"iterations": 3, "realizations": 2, "width": 2, "progress": False}
    res = jaxilc.sweep(NS["policy"], NS["plant"], NS["target"], tmp_path / "s",
                       grid={"policy": {"sqp": NS["policy"], "gradient": other}, "u0": {"a": u_a, "b": u_b}},
                       **common)
    assert res.configs == [{"policy": p, "u0": u} for p in ("sqp", "gradient") for u in ("a", "b")]
    # each configuration equals a sweep of that policy and u0 alone (the same compiled program;
    # run_loop itself is checked against study above)
    for c, (policy, u0) in enumerate([(NS["policy"], u_a), (NS["policy"], u_b), (other, u_a), (other, u_b)]):
        alone = jaxilc.sweep(policy, NS["plant"], u0, tmp_path / str(c), grid={"u0": {"x": u0}}, **common)
        assert _bits({"rms": res.result["rms"][c]}, {"rms": alone.result["rms"][0]}), c
    assert not np.array_equal(res.result["rms"][0], res.result["rms"][2])
    # the list form: each dict sets what it sets, the rest is the base
    res = jaxilc.sweep(NS["policy"], NS["plant"], NS["target"], tmp_path / "l",
                       configs=[{"noise_std": 0.0}, {"plant": NS["model"], "noise_std": 0.0}], **common)
    assert res.configs == [{"noise_std": 0.0}, {"noise_std": 0.0, "plant": "plant0"}]
    assert np.array_equal(res.result["rms"][0, 0], res.result["rms"][0, 1])  # no noise: realizations agree
    alone = jaxilc.sweep(NS["policy"], NS["model"], NS["target"], tmp_path / "m", configs=[{"noise_std": 0.0}],
                         **common)
    assert _bits({"rms": res.result["rms"][1]}, {"rms": alone.result["rms"][0]})
    assert not np.array_equal(res.result["rms"][0], res.result["rms"][1])


def test_bad_input_is_refused_before_any_work(reference, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    bad = {
        "unknown configuration key 'cc'": {"grid": {"cc": [0.1]}},
        "unknown configuration key 'eta0'": {"grid": None, "configs": [{"eta0": 1.0}]},
        "grid or configs, not both": {"configs": [{"c": 0.1}]},
        "multiple of width": {"chunk_size": 6},
        "must have the shape": {"grid": {"c": np.zeros((2, 3))}},
        "keep must name": {"keep": ("rms", "x")},
        r"params\[.c.\]: where\(policy\) must pick numeric leaves": {"params": {"c": lambda p: p.solver}},
        "noise_std must be": {"grid": {"noise_std": [-1.0]}},
        "realizations must be": {"realizations": 0},
    }
    for message, kw in bad.items():
        with pytest.raises(ValueError, match=message):
            _sweep(tmp_path / "never", **kw)
        assert not (tmp_path / "never").exists() or not any((tmp_path / "never").iterdir())
    with pytest.raises(ValueError, match="out .* is not writable"):
        _sweep(blocker / "sweep")
    # a folder that holds another sweep: refused, nothing overwritten
    manifest = (reference.folder / "manifest.json").read_bytes()
    with pytest.raises(ValueError, match="holds another sweep: its configurations differ"):
        _sweep(reference.folder, grid={"noise_std": [1e-6], "c": [0.3]})
    with pytest.raises(ValueError, match="holds another sweep: its settings"):
        _sweep(reference.folder, iterations=4)
    with pytest.raises(ValueError, match="chunks of 4"):
        _sweep(reference.folder, chunk_size=8)
    assert (reference.folder / "manifest.json").read_bytes() == manifest
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty and holds no sweep"):
        _sweep(tmp_path / "full")
    with pytest.raises(ValueError, match="cannot reach the Dask scheduler"):
        _sweep(tmp_path / "d", executor=jaxilc.executors.DaskExecutor("tcp://127.0.0.1:9", timeout=1))
    assert not (tmp_path / "d" / "manifest.json").exists()
    with pytest.raises(ValueError, match="holds no sweep"):
        jaxilc.load_sweep(tmp_path / "full")
