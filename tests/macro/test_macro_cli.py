"""``rvefarm fem``: registered on its own parser, so this test does not depend on other commands."""

import argparse
import json
from pathlib import Path

import pytest

from api.commands import fem

SCENES = Path(__file__).resolve().parents[2] / "scenes"


def _parser():
    parser = argparse.ArgumentParser(prog="rvefarm")
    fem.register(parser.add_subparsers(dest="command"))
    return parser


def test_fem_command_writes_result_and_plot(tmp_path, capsys):
    out = tmp_path / "out"
    # the scene file with a solver tolerance no default has, to see that the file's values are used
    text = (SCENES / "biaxial-smooth-small.toml").read_text()
    assert text.count("\nmax_iter = 20") == 1
    scene = tmp_path / "biaxial-smooth-small.toml"
    scene.write_text(text.replace("\nmax_iter = 20", "\ntol = 2.5e-4\nmax_iter = 20"))
    args = _parser().parse_args(["fem", str(scene), "--material", "neo-hookean", "--out", str(out), "--steps", "4"])
    assert args.func(args) == 0
    doc = json.loads((out / "result.json").read_text())
    assert doc["kind"] == "fem" and doc["test"] == "biaxial" and doc["dem_steps"] == 0
    assert doc["params"]["material"]["kind"] == "neo-hookean"
    assert doc["params"]["loading"]["steps"] == 4 and doc["params"]["solver"]["tol"] == 2.5e-4  # from the scene file
    assert doc["params"]["units"]["sigma0"] == "N/m"
    c = doc["curves"]
    n = len(c["E"])
    assert n == 5 and len(doc["newton"]) == n
    for key in ("sigma", "p", "q", "E_v", "reaction", "displacement"):
        assert len(c[key]) == n
    assert c["sigma"][-1][0][0] == pytest.approx(-1.0e5, rel=1e-5)
    assert doc["wall_time_s"] > 0
    assert len(doc["fields"]) == n and len(doc["fields"][0]["F"]) == 4
    assert (out / "curves.png").stat().st_size > 1000
    assert json.loads(capsys.readouterr().out)["status"] == "finished"


def test_fem_command_invalid_scene_is_a_value_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nscene = "shear"\nsigma0 = 1e5\n[loading]\nsteps = 0\n')
    args = _parser().parse_args(["fem", str(bad), "--out", str(tmp_path / "o")])
    with pytest.raises(ValueError, match="loading.steps"):
        args.func(args)
