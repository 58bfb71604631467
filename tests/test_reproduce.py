"""``jaxilc reproduce``: every file with the documented keys; refusals before any work."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from jaxilc import cli, reproduce, stage

PNG = b"\x89PNG"


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    cli.main(["reproduce", "--out", str(out), "--quick"])
    return out


def test_quick_run_writes_every_figure_and_the_documented_results(quick_run):
    for name in reproduce.FIGURES:
        data = (quick_run / name).read_bytes()
        assert data.startswith(PNG) and len(data) > 5000, name
    assert not list(quick_run.glob("*.tmp"))
    results = json.loads((quick_run / "results.json").read_text())
    assert set(results) >= {"sigma_um", "studies", "findings", "settings", "rejected_steps", "output_acceleration_m_s2"}
    accel = results["output_acceleration_m_s2"]
    assert set(accel["per_study"]) == set(results["rejected_steps"]["per_study"])
    for job, peaks in accel["per_study"].items():
        assert set(peaks) == {"inputs", "input", "nl2", "stage"}
        steps, iterations = results["rejected_steps"]["of_steps_each"][job], results["settings"]["iterations"]
        assert peaks["inputs"] * iterations == steps * (iterations + 1)  # every iterate, the start included
    assert accel["max"] == {k: max(p[k] for p in accel["per_study"].values()) for k in ("input", "nl2", "stage")}
    assert set(results["rejected_steps"]["per_study"]) == set(results["settings"]["seconds_per_study"])
    assert not any(results["rejected_steps"]["per_study"].values())  # the study's regime: every QP solves
    assert set(results["sigma_um"]) == {"lm", "nl1", "nl2"}
    assert set(results["studies"]) == {name[:-4] for name in reproduce.FIGURES}
    along = results["studies"]["model_errors_along"]
    assert set(along) == {"LM run", "NL1 run"}
    for curves in along.values():
        assert set(curves) == {f"{a} - {b}" for a, b in stage.PAIRS_ALONG}
        for band in curves.values():
            assert len(band["median"]) == results["settings"]["iterations"] + 1
            assert np.all(np.array(band["lo"]) <= np.array(band["hi"])) and min(band["lo"]) > 0
    for finding in results["findings"]:
        assert set(finding) == {"finding", "reproduced", "evidence"} and isinstance(finding["reproduced"], bool)
    assert len(results["findings"]) == 5
    assert set(results["hypothesis"]["per_start"]) == set(stage.INITIAL_INPUTS)
    for verdict in results["hypothesis"]["per_start"].values():
        assert verdict["holds"] == (verdict["faster"] or verdict["lower"])
    settings = results["settings"]
    assert settings["realizations"] == reproduce.QUICK.realizations and settings["truth"] == "nl2"
    assert settings["stage"] == "precision"
    K = settings["iterations"]
    for curve in results["studies"]["error_vs_iteration_init_xi"].values():
        assert len(curve["median"]) == K + 1
        assert np.all(np.array(curve["lo"]) <= np.array(curve["hi"]))
    # the rms of the initial input is the same whichever model gives the derivatives
    xi = results["studies"]["error_vs_iteration_init_xi"]
    assert xi["LM"]["median"][0] == pytest.approx(xi["NL1"]["median"][0], rel=1e-9)
    assert xi["LM"]["median"][0] == pytest.approx(results["initial_rms_um"]["constant_velocity"], rel=1e-3)


def test_output_acceleration_is_the_second_difference_of_each_answer():
    rng = np.random.default_rng(0)
    u = rng.standard_normal((2, 3, 4, 30, 2)) * 1e-6  # (C, R, K+1, N, 2)
    v = rng.standard_normal((1, 2, 4, 30, 2)) * 1e-6
    runs = {("a", "LM", "x"): SimpleNamespace(result=SimpleNamespace(u=u)),
            ("b", "NL1", "y"): SimpleNamespace(result=SimpleNamespace(u=v))}
    got = reproduce.output_acceleration(runs, {"cube": lambda w: w**3 * 1e12}, 0.01)

    def peak(w):
        return float(np.abs(np.diff(w, n=2, axis=-2)).max()) / 0.01**2

    assert got["per_study"]["a/LM/x"] == {"inputs": 24, "input": pytest.approx(peak(u), rel=1e-12),
                                          "cube": pytest.approx(peak(u**3 * 1e12), rel=1e-12)}
    assert got["per_study"]["b/NL1/y"]["inputs"] == 8
    assert got["max"]["cube"] == pytest.approx(max(peak(u**3 * 1e12), peak(v**3 * 1e12)), rel=1e-12)


def test_existing_results_are_not_overwritten_without_force(quick_run, capsys):
    before = (quick_run / "results.json").read_bytes()
    with pytest.raises(SystemExit):
        cli.main(["reproduce", "--out", str(quick_run), "--quick"])
    assert "--force" in capsys.readouterr().err
    assert (quick_run / "results.json").read_bytes() == before


@pytest.mark.parametrize(
    "flags,message",
    [
        (["--realizations=-3"], "positive integer"),
        (["--iterations", "0"], "positive integer"),
        (["--c=-0.5"], "c must be non-negative"),
        (["--c-grid", "0.2", "-1"], "c must be non-negative"),
        (["--truth", "nl3"], "invalid choice"),
        (["--stage", "ballscrew"], "invalid choice"),
        (["--noise-std=-1e-6"], "non-negative"),
        (["--max-active", "0"], "max_active must be a positive integer"),
        (["--width", "0"], "width must be a positive integer"),
    ],
)
def test_invalid_flags_are_refused_before_any_work(tmp_path, capsys, flags, message):
    with pytest.raises(SystemExit):
        cli.main(["reproduce", "--out", str(tmp_path / "never"), *flags])
    assert message in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


def test_the_simulator_plays_the_machine_of_a_study():
    # what truth="stage" changes in a reproduction: the simulator is the plant of the studies
    import jaxilc

    truth = stage.machine("stage")
    u0 = stage.initial_input("constant_velocity")
    np.testing.assert_array_equal(truth(u0), stage.simulator()(u0))
    policy = jaxilc.SQPILC(stage.problem(), stage.load_model("lm"), jacobian=stage.load_jacobian("lm"),
                           constant_jacobian=True)
    res = jaxilc.study(policy, truth, u0, iterations=2, realizations=1)
    assert np.all(res.result.status == jaxilc.Status.SOLVED)
    assert res.summary.median[0, -1] < 0.5 * res.summary.median[0, 0]
    with pytest.raises(ValueError, match="truth must be one of"):
        stage.machine("nl3")


def test_a_study_on_the_hammerstein_stage_uses_its_models_and_machine():
    import jaxilc

    settings = stage.FULL._replace(stage="hammerstein", truth="stage", realizations=1, iterations=2)
    res = stage.study(settings, "NL1")
    u0 = stage.initial_input("constant_velocity", stage="hammerstein")
    assert np.all(res.result.status == jaxilc.Status.SOLVED)
    problem = stage.problem()
    assert res.result.rms[0, 0, 0] == pytest.approx(float(problem.rms(stage.hammerstein()(u0))), rel=1e-12)
    assert res.summary.median[0, -1] < 0.7 * res.summary.median[0, 0]
    # the study's first step is SQP-ILC's on the Hammerstein NL1, from the first measurement
    policy = jaxilc.SQPILC(problem, stage.load_model("nl1", stage="hammerstein"), step_size=settings.eta0,
                           jacobian=stage.load_jacobian("nl1", stage="hammerstein"), feasible_start=False)
    noiseless = stage.study(settings._replace(noise_std=0.0), "NL1")
    one = jaxilc.run(policy, stage.hammerstein(), u0, 1)
    np.testing.assert_allclose(noiseless.result.u[0, 0, 1], one.u[1], rtol=0, atol=1e-12)


def test_findings_follow_the_figures():
    K = np.arange(11)
    fast, slow = 1e-4 * (0.5 ** K + 0.2), 1e-4 * (0.8 ** K + 0.25)
    band = lambda m, w=0.05: {"median": m, "lo": (1 - w) * m, "hi": (1 + w) * m}
    curves = {"LM": band(fast), "NL1": band(slow)}
    finals = {"constant_velocity": 2.0e-5, "time_optimal": 3.0e-5, "refined": 2.1e-5}
    spreads = {"constant_velocity": (1.9e-5, 2.1e-5), "time_optimal": (2.9e-5, 3.1e-5), "refined": (2e-5, 2.2e-5)}
    grid = {"c": [0.1, 0.5, 1.0], "first": [1.0, 1.01, 3.0], "last": [1.5, 1.0, 2.0], "k_first": 10, "k_last": 50}
    found = {f["finding"]: f["reproduced"] for f in stage.findings(curves, finals, spreads, grid)}
    assert list(found.values()) == [True, True, True, True, True]
    # the other way round: NL1 lower and faster, initialisations alike, mid c slow
    curves = {"LM": band(slow), "NL1": band(fast)}
    finals = dict.fromkeys(finals, 2.0e-5)
    spreads = dict.fromkeys(spreads, (1.9e-5, 2.1e-5))
    grid = grid | {"first": [1.0, 2.0, 3.0], "last": [1.0, 1.0, 2.0]}
    found = [f["reproduced"] for f in stage.findings(curves, finals, spreads, grid)]
    assert found == [True, False, False, False, False]
    # lower, but not by a material margin, or with bands that overlap; faster by one iteration only
    lower = {"LM": band(0.98 * slow, 0.001), "NL1": band(slow, 0.001)}
    wide = {"LM": band(0.9 * slow, 0.2), "NL1": band(slow, 0.2)}
    for curves in (lower, wide):
        assert stage.findings(curves, finals, spreads, grid)[1]["reproduced"] is False
    assert stage.findings({"LM": band(0.9 * slow, 0.001), "NL1": band(slow, 0.001)}, finals, spreads,
                          grid)[1]["reproduced"] is True
    one_earlier = {"LM": band(np.r_[fast[1:], fast[-1]]), "NL1": band(fast)}  # there at 6 and 7
    two_earlier = {"LM": band(np.r_[fast[2:], fast[-1], fast[-1]]), "NL1": band(fast)}
    assert stage.findings(one_earlier, finals, spreads, grid)[2]["reproduced"] is False
    assert stage.findings(two_earlier, finals, spreads, grid)[2]["reproduced"] is True


def test_the_hypothesis_is_the_lm_rules_turned_round():
    K = np.arange(11)
    fast, slow = 1e-4 * (0.5 ** K + 0.2), 1e-4 * (0.8 ** K + 0.25)
    band = lambda m, w=0.05: {"median": m, "lo": (1 - w) * m, "hi": (1 + w) * m}
    verdict = stage.hypothesis({"LM": band(slow), "NL1": band(fast)})  # NL1 lower and faster
    assert (verdict["holds"], verdict["faster"], verdict["lower"]) == (True, True, True)
    assert verdict["reach"] == {"LM": None, "NL1": 7}
    verdict = stage.hypothesis({"LM": band(fast), "NL1": band(slow)})
    assert (verdict["holds"], verdict["faster"], verdict["lower"]) == (False, False, False)
    # NL1 there two iterations earlier, to the same floor: faster, not lower
    two_earlier = {"NL1": band(np.r_[fast[2:], fast[-1], fast[-1]]), "LM": band(fast)}
    verdict = stage.hypothesis(two_earlier)
    assert (verdict["holds"], verdict["faster"], verdict["lower"]) == (True, True, False)
    one_earlier = {"NL1": band(np.r_[fast[1:], fast[-1]]), "LM": band(fast)}
    assert stage.hypothesis(one_earlier)["holds"] is False
    # a dip to LM's floor at the first iteration, then up again, is not arriving faster
    dip = {"NL1": band(np.r_[fast[0], fast[-1], 2 * fast[2:]]), "LM": band(fast)}
    verdict = stage.hypothesis(dip)
    assert verdict["reach"] == {"LM": 7, "NL1": None} and verdict["holds"] is False
    # lower by 10 %, the bands apart, reached at the same iteration as LM's 5 % band
    lower = {"NL1": band(0.9 * slow, 0.001), "LM": band(slow, 0.001)}
    verdict = stage.hypothesis(lower)
    assert verdict["lower"] is True and verdict["holds"] is True


def test_the_commands_compile_cache_is_the_folder_given_or_off(monkeypatch, tmp_path):
    import jax

    before = jax.config.jax_compilation_cache_dir
    monkeypatch.delenv("JAXILC_COMPILE_CACHE")  # the suite's own "off"
    try:
        cli._compile_cache(None)  # off by default
        assert jax.config.jax_compilation_cache_dir == before
        cli._compile_cache(str(tmp_path))
        assert jax.config.jax_compilation_cache_dir == str(tmp_path)
        jax.config.update("jax_compilation_cache_dir", before)
        cli._compile_cache("off")
        assert jax.config.jax_compilation_cache_dir == before
        monkeypatch.setenv("JAXILC_COMPILE_CACHE", str(tmp_path / "ours"))
        cli._compile_cache(None)
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "ours")
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
