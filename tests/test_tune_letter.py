"""``jaxilc tune`` on the case study: a small run end to end, and flags refused before any work."""

import json

import numpy as np
import pytest

from jaxilc import cli
from jaxilc.tune_letter import FILES

SMALL = ["--iterations", "3", "--steps", "2", "--realizations", "2", "--held-out", "2"]


def test_a_small_tuning_run_writes_its_report(tmp_path, capsys):
    out = tmp_path / "tune"
    cli.main(["tune", "--out", str(out), *SMALL])
    assert all((out / name).stat().st_size > 0 for name in FILES)
    results = json.loads((out / "tune.json").read_text())
    assert results["experiments"] == {"tuning": 2 * 2 * 4, "grid": 2 * 2 * 4}
    assert len(results["train"]) == len(results["held_out"]) == 3
    judged = results["held_out_comparison"]
    assert len(judged) == 3
    # the tuning history's last held-out value is the comparison's tuned policy, same noise
    tuned = next(v for label, v in judged.items() if label.startswith("tuned"))
    np.testing.assert_allclose(results["held_out"][-1], tuned["mean"], rtol=1e-12)
    eta0, c = (p[-1] for p in results["tuned_params"])
    assert 0 < eta0 <= 1 and c > 0
    assert "held-out realizations" in capsys.readouterr().out
    with pytest.raises(SystemExit):  # a second run does not overwrite it
        cli.main(["tune", "--out", str(out), *SMALL])
    assert "--force" in capsys.readouterr().err


@pytest.mark.parametrize("flags,message", [
    (["--steps", "0"], "steps must be a positive integer"),
    (["--held-out-seed", "0"], "held_out_seed must differ"),
    (["--learning-rate=-1"], "learning_rate must be positive"),
    (["--tuned", "gains"], "invalid choice"),
    (["--measure", "best"], "invalid choice"),
    (["--noise-std=-1e-6"], "non-negative"),
])
def test_invalid_tune_flags_are_refused_before_any_work(tmp_path, capsys, flags, message):
    with pytest.raises(SystemExit):
        cli.main(["tune", "--out", str(tmp_path / "never"), *flags])
    assert message in capsys.readouterr().err
    assert not (tmp_path / "never").exists()
