"""The state on disk (save_state / load_state) and the file-based hardware loop (jaxilc loop),
including a SIGKILL between the measurement and the state: the resumed loop matches an
uninterrupted one bit for bit."""

import json
import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DT, N, circle, same_bits

import jaxilc
from jaxilc import hardware_loop
from jaxilc.cli import main
from jaxilc.demo import servo_plant


def _problem(**kw):
    args = {"Qa": 1e6, "Ra": 1e-2, "a_max": 1.0, "j_max": 40.0} | kw
    return jaxilc.TrackingProblem(kw.pop("target", circle(radius=0.002)), DT, **{k: v for k, v in args.items()
                                                                               if k != "target"})


MODEL = servo_plant(DT, omega_n=2 * np.pi * 8.0, friction=0.2, v_s=0.01, coupling=0.0)
MACHINE = servo_plant(DT, omega_n=2 * np.pi * 8.0, friction=0.3, v_s=0.01)


def _measure(u, trial):
    noise = 1e-6 * np.random.default_rng(trial).standard_normal((N, 2))
    return np.asarray(MACHINE(jnp.asarray(u))) + noise


def _learned(policy, trials=3):
    u = policy.problem.target
    state = policy.init(u, _measure(u, 0))
    for k in range(trials):
        state, _ = policy.step(state, _measure(policy.input(state), k))
    return state


def test_a_rebuilt_policy_reads_the_file_and_another_is_refused(tmp_path):
    policy = jaxilc.SQPILC(_problem(), MODEL, step_size=jaxilc.power_decay(1.0, 0.5))
    path = tmp_path / "s.npz"
    jaxilc.save_state(path, policy, _learned(policy, 1))
    same = jaxilc.SQPILC(_problem(), servo_plant(DT, omega_n=2 * np.pi * 8.0, friction=0.2, v_s=0.01, coupling=0.0),
                         step_size=jaxilc.power_decay(1.0, 0.5))
    jaxilc.load_state(path, same)  # rebuilt from scratch: the same digest
    others = {
        "N = 30": jaxilc.SQPILC(_problem(target=circle(30, 0.002)), MODEL),
        "target differ": jaxilc.SQPILC(_problem(target=circle(radius=0.003)), MODEL),
        "a_max differ": jaxilc.SQPILC(_problem(a_max=2.0), MODEL),
        "Qa differ": jaxilc.SQPILC(_problem(Qa=1e5), MODEL),
        "other parameters, model": jaxilc.SQPILC(_problem(), MODEL, step_size=jaxilc.power_decay(1.0, 0.6)),
        "other parameters, model ": jaxilc.SQPILC(_problem(), MACHINE, step_size=jaxilc.power_decay(1.0, 0.5)),
        "not of this GradientILC": jaxilc.GradientILC(_problem(), MODEL, gain=0.5),
    }
    for message, other in others.items():
        with pytest.raises(ValueError, match=message.strip()):
            jaxilc.load_state(path, other)


def test_damaged_files_are_refused(tmp_path):
    policy = jaxilc.SQPILC(_problem(), MODEL)
    good = tmp_path / "s.npz"
    jaxilc.save_state(good, policy, _learned(policy, 1))
    data = good.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated or corrupted"):
        jaxilc.load_state(tmp_path / "cut.npz", policy)
    flipped = bytearray(data)
    flipped[len(data) // 3] ^= 0xFF  # inside an array's bytes
    (tmp_path / "flip.npz").write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="corrupted"):
        jaxilc.load_state(tmp_path / "flip.npz", policy)
    # a well-formed file of another format version
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays["__meta__"].tobytes())
    meta["version"] = 99
    arrays["__meta__"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(tmp_path / "v99.npz", **arrays)
    with pytest.raises(ValueError, match="format version 99"):
        jaxilc.load_state(tmp_path / "v99.npz", policy)
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="not a jaxilc state file"):
        jaxilc.load_state(tmp_path / "other.npz", policy)
    with pytest.raises(ValueError, match="no such state file"):
        jaxilc.load_state(tmp_path / "missing.npz", policy)
    assert zipfile.is_zipfile(good)


def test_save_state_checks_its_arguments(tmp_path):
    policy = jaxilc.SQPILC(_problem(), MODEL)
    state = _learned(policy, 1)
    with pytest.raises(ValueError, match="policy must be a jaxilc Policy"):
        jaxilc.save_state(tmp_path / "s.npz", MODEL, state)
    with pytest.raises(ValueError, match="metadata must be JSON"):
        jaxilc.save_state(tmp_path / "s.npz", policy, state, {"x": object()})
    assert not (tmp_path / "s.npz").exists()


_SETUP = """
import numpy as np
import jaxilc
from jaxilc.demo import servo_plant
DT, N = 0.01, 24
t = np.arange(N) / N
circle = 0.002 * np.stack([np.sin(2 * np.pi * t), np.cos(2 * np.pi * t) - 1], 1)
problem = jaxilc.TrackingProblem(circle, DT, Qa=1e6, Ra=1e-2, a_max=1.0, j_max=40.0)
policy = jaxilc.SQPILC(problem, servo_plant(DT, omega_n=2 * np.pi * 8.0, friction=0.2, v_s=0.01, coupling=0.0),
                       step_size=jaxilc.power_decay(1.0, 0.5))
u0 = problem.target
"""


def _machine_round(folder, trial, fmt="npy"):
    """The machine: run u_trial, write y_trial (under another name first, then renamed)."""
    u = hardware_loop.read_array(hardware_loop.trial_file(folder, "u", trial, fmt), fmt)
    tmp = folder / f"tmp.{fmt}"
    hardware_loop.write_array(tmp, _measure(u, trial), fmt)
    os.replace(tmp, hardware_loop.trial_file(folder, "y", trial, fmt))


def _session(folder, policy, u0, trials, fmt="npy"):
    """``trials`` rounds of the loop (one policy object: compiled once) and the machine."""
    for k in range(trials):
        hardware_loop.loop(folder, policy, u0, fmt=fmt, log=lambda _: None)
        _machine_round(folder, k, fmt)
    hardware_loop.loop(folder, policy, u0, fmt=fmt, log=lambda _: None)


def test_loop_killed_between_measurement_and_state_resumes_bit_for_bit(tmp_path):
    setup = tmp_path / "setup.py"
    setup.write_text(_SETUP)
    policy, u0 = hardware_loop.load_setup(setup)
    calm, killed = tmp_path / "calm", tmp_path / "killed"
    _session(calm, policy, u0, 5)

    _session(killed, policy, u0, 2)  # trials 0, 1 processed; u_0002 awaits its measurement
    _machine_round(killed, 2)
    dying = textwrap.dedent(f"""
        import os, signal
        import jaxilc.hardware_loop as h
        real = h.save_state
        def save_then_die(path, policy, state, metadata):
            os.kill(os.getpid(), signal.SIGKILL)  # u_0003 is written, the state is not
        h.save_state = save_then_die
        from jaxilc.cli import main
        main(["loop", "--setup", {str(setup)!r}, "--dir", {str(killed)!r}])
    """)
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", dying], check=False, cwd=root, capture_output=True, text=True,
                          env=os.environ | {"PYTHONPATH": str(root)})
    assert proc.returncode == -9, proc.stderr
    written_by_the_killed = (killed / "u_0003.npy").read_bytes()
    assert written_by_the_killed == (calm / "u_0003.npy").read_bytes()  # another process, the same bits
    assert jaxilc.load_state(killed / "state.npz", policy).metadata["trial"] == 2
    main(["loop", "--setup", str(setup), "--dir", str(killed)])  # the restart, by the CLI: trial 2 again
    for k in range(3, 5):
        _machine_round(killed, k)
        hardware_loop.loop(killed, policy, u0, log=lambda _: None)

    for k in range(6):
        assert np.array_equal(np.load(calm / f"u_{k:04d}.npy"), np.load(killed / f"u_{k:04d}.npy")), k
    a, b = jaxilc.load_state(calm / "state.npz", policy), jaxilc.load_state(killed / "state.npz", policy)
    assert same_bits(a.state, b.state) and a.metadata == b.metadata
    assert (calm / "trials.csv").read_text() == (killed / "trials.csv").read_text()
    rows = np.genfromtxt(calm / "trials.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert list(rows["trial"]) == [0, 1, 2, 3, 4]
    assert rows["measured_rms"][-1] < 0.5 * rows["measured_rms"][0]  # it learns


def test_loop_in_csv_matches_npy(tmp_path):
    setup = tmp_path / "setup.py"
    setup.write_text(_SETUP)
    policy, u0 = hardware_loop.load_setup(setup)
    _session(tmp_path / "npy", policy, u0, 2)
    _session(tmp_path / "csv", policy, u0, 2, fmt="csv")
    assert np.array_equal(np.load(tmp_path / "npy" / "u_0002.npy"),
                          np.loadtxt(tmp_path / "csv" / "u_0002.csv", delimiter=","))


def test_loop_refuses_bad_input_before_any_work(tmp_path, capsys):
    setup = tmp_path / "setup.py"
    setup.write_text(_SETUP)
    blocker = tmp_path / "file"
    blocker.write_text("")
    np.save(tmp_path / "u_short.npy", np.zeros((5, 2)))
    (tmp_path / "nopolicy.py").write_text("x = 1\n")
    cases = {
        "not writable": ["--setup", str(setup), "--dir", str(blocker / "run")],
        "must define `policy`": ["--setup", str(tmp_path / "nopolicy.py"), "--dir", str(tmp_path / "a")],
        "no such file": ["--setup", str(tmp_path / "none.py"), "--dir", str(tmp_path / "a")],
        "5 samples": ["--setup", str(setup), "--dir", str(tmp_path / "a"), "--u0", str(tmp_path / "u_short.npy")],
        "--poll must be positive": ["--setup", str(setup), "--dir", str(tmp_path / "a"), "--poll", "0"],
    }
    for message, argv in cases.items():
        with pytest.raises(SystemExit):
            main(["loop", *argv])
        assert message in capsys.readouterr().err
    # a folder whose first input is another u0
    main(["loop", "--setup", str(setup), "--dir", str(tmp_path / "b")])
    np.save(tmp_path / "u_other.npy", np.zeros((N, 2)))
    with pytest.raises(SystemExit):
        main(["loop", "--setup", str(setup), "--dir", str(tmp_path / "b"), "--u0", str(tmp_path / "u_other.npy")])
    assert "another first input" in capsys.readouterr().err
    # a measurement of the wrong shape is refused, and nothing is written
    np.save(tmp_path / "b" / "y_0000.npy", np.zeros((N - 1, 2)))
    with pytest.raises(ValueError, match="has shape"):
        hardware_loop.loop(tmp_path / "b", hardware_loop.load_setup(setup)[0])
    assert not (tmp_path / "b" / "state.npz").exists()
