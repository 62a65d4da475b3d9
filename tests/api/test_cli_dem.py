"""`rvefarm prepare` and `rvefarm dem`: the JSON and files docs/design.md section 5 promises."""

import json

import numpy as np

from api.cli import main
from worker.io import load_state


def test_prepare_prints_the_contract_and_saves_the_state(tmp_path, capsys):
    out = tmp_path / "rve.npz"
    rc = main(["prepare", "--n", "30", "--seed", "2", "--out", str(out)])
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0
    for k in ("n", "phi", "z", "z_nr", "rattlers", "p_over_sigma0", "sigma", "residual", "dem_steps", "wall_time_s"):
        assert k in doc, k
    assert doc["n"] == 30 and abs(doc["p_over_sigma0"] - 1) < 1e-3 and doc["residual"] < 1e-5
    st = load_state(out)
    assert st.n == 30 and st.params.seed == 2


def test_dem_writes_result_and_plot(tmp_path, capsys):
    d = tmp_path / "bx"
    rc = main(["dem", "biaxial", "--n", "30", "--strain", "0.01", "--points", "3", "--out", str(d), "--no-progress"])
    assert rc == 0
    doc = json.loads((d / "result.json").read_text())
    assert doc["kind"] == "dem" and doc["test"] == "biaxial" and doc["dem_steps"] > 0
    assert doc["params"]["kappa"]["value"] == 1000.0 and doc["params"]["strain"] == 0.01
    c = doc["curves"]
    for k in ("E", "sigma", "p", "q", "E_v", "phi", "z"):
        assert len(c[k]) == 4, k
    E = np.array(c["E"])
    np.testing.assert_allclose(-E[:, 1, 1], [0, 0.01 / 3, 0.02 / 3, 0.01], atol=1e-12)
    S = np.array(c["sigma"])
    assert np.all(np.abs(S[1:, 0, 0] / 1e5 + 1) < 0.1)  # lateral servo holds sigma_xx near -sigma0
    assert (d / "curves.png").stat().st_size > 0


def test_bad_option_is_a_clear_error(tmp_path, capsys):
    rc = main(["prepare", "--n", "1"])
    assert rc == 2
    assert "n must be an integer >= 2" in capsys.readouterr().err
