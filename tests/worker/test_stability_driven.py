"""The stability study's driven protocol and its honest count: det Q with a seed error bar,
unstable points counted beyond it, the count fitted against N^-1/2."""

import math

import numpy as np
import pytest

from worker.params import DemParams
from worker.stability import StudySettings, fit_inv_sqrt_n, run_study, seed_statistics, setting_label

LAB = setting_label(0.01, 2e-5)


def _case(n, seed, values):
    return {
        "n": n,
        "seed": seed,
        "points": [
            {"k": k, "strain": [[0.0, 0.0], [0.0, -1e-3 * k]], "settings": {LAB: {"detq": {"normalised": v}}}}
            for k, v in enumerate(values)
        ],
    }


def test_seed_statistics_in_closed_form():
    cases = [_case(400, 1, [1.0, 0.2, -0.5]), _case(400, 2, [1.0, -0.2, -0.7]), _case(400, 3, [1.0, 0.3, -0.6])]
    (row,) = seed_statistics(cases, LAB, unstable_se=2.0)
    p1, p2 = row["points"][1], row["points"][2]
    assert p1["detq_mean"] == pytest.approx(0.1) and p1["detq_se"] == pytest.approx(
        np.std([0.2, -0.2, 0.3], ddof=1) / math.sqrt(3)
    )
    assert p1["unstable"] is False  # 0.1 - ... : within its bar of 0
    assert p2["detq_mean"] == pytest.approx(-0.6) and p2["detq_se"] == pytest.approx(0.1 / math.sqrt(3))
    assert p2["unstable"] is True  # -0.6 + 2 * 0.0577 < 0
    assert row["points"][0]["detq_se"] == 0.0 and row["points"][0]["unstable"] is False
    assert row["unstable_beyond_noise"] == 1 and row["seeds"] == [1, 2, 3]
    # written into every case's point too
    assert cases[1]["points"][2]["settings"][LAB]["detq"]["detq_se"] == pytest.approx(0.1 / math.sqrt(3))
    # one seed: no error bar, no count
    (one,) = seed_statistics([_case(400, 1, [1.0, -0.5])], LAB)
    assert one["points"][1]["detq_se"] is None and one["unstable_beyond_noise"] is None


def test_the_fit_against_inverse_sqrt_n():
    rows = [
        {"inv_sqrt_n": 1 / math.sqrt(n), "unstable_beyond_noise": 2.0 + 300.0 / math.sqrt(n)}
        for n in (400, 1024, 3025, 4900)
    ]
    fit = fit_inv_sqrt_n(rows)
    assert fit["slope"] == pytest.approx(300.0) and fit["intercept"] == pytest.approx(2.0)
    assert fit["slope_se"] == pytest.approx(0.0, abs=1e-9) and fit["sizes"] == 4
    noisy = [dict(r, unstable_beyond_noise=v) for r, v in zip(rows, (17, 12, 8, 5))]
    fit = fit_inv_sqrt_n(noisy)
    x = np.array([r["inv_sqrt_n"] for r in rows])
    coef, cov = np.polyfit(x, [17, 12, 8, 5], 1, cov="unscaled")
    resid = np.array([17, 12, 8, 5]) - np.polyval(coef, x)
    assert fit["slope"] == pytest.approx(coef[0])
    assert fit["slope_se"] == pytest.approx(math.sqrt(cov[0, 0] * np.sum(resid**2) / 2))
    assert fit_inv_sqrt_n(rows[:2])["slope_se"] is None  # two sizes: a line, no error
    assert fit_inv_sqrt_n(rows[:1]) is None
    assert fit_inv_sqrt_n([dict(r, unstable_beyond_noise=None) for r in rows]) is None
    # the raw count, every seed a point: two seeds per size scattered +-1 about the same line
    cases = [
        {"inv_sqrt_n": 1 / math.sqrt(n), "unstable": 2.0 + 300.0 / math.sqrt(n) + d}
        for n in (400, 1024, 3025)
        for d in (-1.0, 1.0)
    ]
    raw = fit_inv_sqrt_n(cases, key="unstable")
    assert raw["slope"] == pytest.approx(300.0) and raw["intercept"] == pytest.approx(2.0)
    assert raw["sizes"] == 3 and raw["points"] == 6 and raw["slope_se"] > 0
    assert raw["model"].startswith("unstable =")
    assert fit_inv_sqrt_n(cases[:2], key="unstable") is None  # one size, two seeds: no line


@pytest.fixture(scope="module")
def both(prepared):
    """The same tiny study (N = 100, 2 seeds, every increment) under both protocols."""
    kw = dict(
        strain=0.01,
        dE=2e-3,
        points=5,
        sizes=(100,),
        seeds=(1, 2),
        sweep_n=100,
        sweeps=False,
        stress=False,
        condensed=False,
    )
    out = {}
    for proto in ("relaxed", "driven"):
        out[proto] = run_study(
            StudySettings(protocol=proto, **kw), DemParams(), get_sample=lambda p: (prepared(p.n, p.seed), None)
        )
    return out


@pytest.mark.slow
def test_the_driven_protocol_keeps_the_flowing_state_and_measures_plasticity_in_the_variation(both):
    rel, drv = both["relaxed"]["cases"][0], both["driven"]["cases"][0]
    p = DemParams()
    for pr, pd in zip(rel["points"], drv["points"]):
        # relaxed: the base run relaxes to the tolerance; driven: no relaxation, the drive's flowing
        # state (out of equilibrium, far fewer DEM steps)
        assert pr["base"]["residual"] < p.tol <= pd["base"]["residual"]
        assert pd["base"]["dem_steps"] < pr["base"]["dem_steps"]
        sr, sd = pr["settings"][LAB], pd["settings"][LAB]
        # eps relative to the variation in the driven protocol (eps_ratio = eps / (df max|dF|))
        assert sd["eps_ratio"] == pytest.approx(0.01, rel=1e-9)
        assert sr["eps_ratio"] != pytest.approx(0.01)
    # contacts slide while the variation runs (read at its end, no relaxation after it); after a
    # relaxation the relaxed protocol reads none
    assert max(pt["settings"][LAB]["sliding_fraction_variation"] for pt in drv["points"]) > 0.01
    assert max(pt["settings"][LAB]["sliding_fraction_variation"] for pt in rel["points"]) == 0.0
    # the contacts' sliding work during the variation's drive (frictional dissipation), and the
    # external work of that drive: compression does positive work, part of it dissipated
    for pt in drv["points"]:
        e = pt["settings"][LAB]
        assert e["frictional_dissipation_variation"] >= 0.0 and e["external_work_variation"] > 0.0
        assert (
            e["dissipation_to_work_variation"] == e["frictional_dissipation_variation"] / e["external_work_variation"]
        )
    assert max(pt["settings"][LAB]["dissipation_to_work_variation"] for pt in drv["points"][1:]) > 0.01
    # the base state is the path's next state, reached by the same kind of drive: its pressure
    # within a few per cent of the path's at the next sample
    for a, b in zip(drv["points"][:-1], drv["points"][1:]):
        assert a["base"]["p"] == pytest.approx(b["p"], rel=0.05)


@pytest.mark.slow
def test_the_study_result_has_the_error_bars_counts_and_fit(both):
    res = both["driven"]
    assert res["params"]["study"]["protocol"] == "driven"
    (row,) = res["summary"]["by_size_seeds"]
    assert row["n"] == 100 and row["seeds"] == [1, 2] and len(row["points"]) == 5
    assert isinstance(row["unstable_beyond_noise"], int)
    assert all(pt["detq_se"] is not None for pt in row["points"])
    assert res["fit"] is None  # one size
    for c in res["cases"]:
        assert all("detq_se" in pt["settings"][LAB]["detq"] for pt in c["points"])


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(protocol="frozen"), "protocol"),
        (dict(eps_relative=0.0), "eps_relative"),
        (dict(eps_floor=1e-2, eps_cap=1e-3), "eps_floor"),
        (dict(unstable_se=-1.0), "unstable_se"),
    ],
)
def test_bad_protocol_settings_name_the_field(kw, field):
    with pytest.raises(ValueError, match=field):
        StudySettings(**kw)


def test_the_command_line_options():
    from api.cli import build_parser
    from api.commands.stability import study_from_args

    args = build_parser().parse_args(
        ["stability", "--protocol", "driven", "--seeds", "3", "--strain", "0.01", "--de", "1e-3"]
    )
    st = study_from_args(args)
    assert st.protocol == "driven" and st.seeds == (1, 2, 3) and st.points == 10 and st.eps_relative == 0.01
    assert st.df == 1.0  # the driven variation is dE long
    st = study_from_args(build_parser().parse_args(["stability", "--seeds", "4", "7"]))
    assert st.seeds == (4, 7) and st.protocol == "driven"  # the command's default
    assert st.eps_list_df == 1.0 and st.eps_relative_list == (1e-3, 1e-2, 1e-1, 1.0)
    st = study_from_args(build_parser().parse_args(["stability", "--protocol", "relaxed", "--seeds", "4", "7"]))
    assert st.seeds == (4, 7) and st.protocol == "relaxed" and st.points == 20 and st.eps_relative is None
    assert st.df == 0.01 and st.eps_list_df == 0.01


def _study(cases, dE=1e-3):
    return {"params": {"study": {"df": 0.01, "eps": 2e-5, "dE": dE}}, "cases": cases}


def test_the_fe2_count_uses_one_cells_seed_scatter_by_hand():
    from worker.stability import fe2_unstable_count, seed_sigma

    # three seeds of N = 400 at k = 0, 1, 2 (loads 0, 1e-3, 2e-3): sigma = std over the seeds
    study = _study([_case(400, 1, [1.0, 0.2, -0.5]), _case(400, 2, [1.0, -0.2, -0.7]), _case(400, 3, [1.0, 0.3, -0.6])])
    load, sigma, K = seed_sigma(study, 400)
    s1, s2 = np.std([0.2, -0.2, 0.3], ddof=1), np.std([-0.5, -0.7, -0.6], ddof=1)  # 0.2646, 0.1
    assert K == 3 and load.tolist() == [0.0, 1e-3, 2e-3]
    assert sigma == pytest.approx([0.0, s1, s2])
    # an FE2 history of 3 points at loads 0, 1e-3, 1.5e-3 (interpolated sigma), 2e-3 and 3e-3 (past the study)
    fe2 = {
        "detq": {
            "load": [0.0, -1e-3, -1.5e-3, -2e-3, -3e-3],
            "normalised": [
                [1.0, 1.0, 1.0],
                [-0.1, -0.6, 0.5],  # sigma 0.2646: -0.6 + 0.529 < 0 only
                [-0.1, -0.4, None],  # sigma (s1 + s2) / 2 = 0.1823: -0.4 + 0.3646 < 0; None not counted
                [-0.15, -0.25, 0.1],  # sigma 0.1: -0.25 + 0.2 < 0 only
                [-9.0, -9.0, -9.0],  # beyond the study's path: not counted
            ],
        }
    }
    r = fe2_unstable_count(fe2, study, n=400, unstable_se=2.0)
    assert [s["load"] for s in r["steps"]] == [0.0, 1e-3, 1.5e-3, 2e-3]
    assert [s["points"] for s in r["steps"]] == [3, 3, 2, 3]
    assert [s["raw"] for s in r["steps"]] == [0, 2, 2, 2]
    assert [s["beyond_noise"] for s in r["steps"]] == [0, 1, 1, 1]
    assert r["steps"][2]["sigma"] == pytest.approx(0.5 * (s1 + s2))
    assert (r["raw"], r["beyond_noise"], r["point_steps"]) == (6, 3, 11)
    assert r["first_raw_load"] == 1e-3 and r["first_beyond_noise_load"] == 1e-3
    # the figure files of paper_figures: min det Q per step and point, normalised at step 0 here
    fig = {"fe2": {"x": [0.0, 1e-3]}, "detq_min": [[2.0, 4.0], [-1.0, 1.0]]}
    r2 = fe2_unstable_count(fig, study)
    assert r2["steps"][1]["raw"] == 1 and r2["steps"][1]["beyond_noise"] == 0  # -0.5 + 0.529 > 0
    # one seed has no scatter: refused by name
    with pytest.raises(ValueError, match="fewer than 2 seeds"):
        fe2_unstable_count(fe2, _study([_case(400, 1, [1.0, 0.2])]))
    with pytest.raises(ValueError, match="no case of N = 1024"):
        fe2_unstable_count(fe2, study, n=1024)


def test_the_fe2_count_command_writes_its_counts(tmp_path, capsys):
    import json

    from api.cli import main

    study = _study([_case(400, 1, [1.0, 0.2, -0.5]), _case(400, 2, [1.0, -0.2, -0.7]), _case(400, 3, [1.0, 0.3, -0.6])])
    (tmp_path / "study.json").write_text(json.dumps(study))
    fe2 = {"detq": {"load": [0.0, 1e-3], "normalised": [[1.0, 1.0], [-0.6, -0.1]]}}
    (tmp_path / "run.json").write_text(json.dumps(fe2))
    out = tmp_path / "count"
    argv = ["stability", "--fe2-count", str(tmp_path / "run.json"), "--noise-from", str(tmp_path / "study.json")]
    assert main(argv + ["--out", str(out)]) == 0
    doc = json.loads((out / "fe2_count.json").read_text())
    r = doc["counts"][str(tmp_path / "run.json")]
    assert doc["kind"] == "fe2_count" and (r["raw"], r["beyond_noise"]) == (2, 1)
    assert '"beyond_noise": 1' in capsys.readouterr().out
    assert main(["stability", "--fe2-count", str(tmp_path / "run.json"), "--out", str(out)]) != 0
    assert "needs --noise-from" in capsys.readouterr().err
    # a missing or broken file is named, with no traceback
    assert main(argv[:2] + [str(tmp_path / "nope.json")] + argv[3:] + ["--out", str(out)]) == 2
    assert "--fe2-count: no such file" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{not json")
    assert main(["stability", "--merge", str(tmp_path / "bad.json"), "--out", str(out)]) == 2
    assert "--merge:" in capsys.readouterr().err


@pytest.mark.slow
def test_the_driven_sweeps_and_stress_test_vary_eps_relative_to_the_variation(prepared, tmp_path):
    from api.commands.stability import plot_all

    st = StudySettings(
        protocol="driven",
        strain=0.004,
        dE=2e-3,
        points=2,
        sizes=(100,),
        sweep_n=100,
        df=1.0,
        df_list=(0.5, 1.0),
        eps_list_df=1.0,
        eps_relative_list=(0.01, 0.1),
        stress_inertial=(5e-4,),
        condensed=False,
    )
    res = run_study(st, DemParams(), get_sample=lambda p: (prepared(p.n, p.seed), None), cache_dir=tmp_path / "parts")
    (case,) = res["cases"]
    default = setting_label(1.0, 2e-5)
    # eps_rel = the study's eps_relative at the study's df is the default setting itself (one
    # piece), the other value a setting of its own; the df sweep's df = 1 is the default too
    assert [(r["eps_rel"], r["label"]) for r in res["summary"]["by_eps"]] == [
        (0.01, default),
        (0.1, setting_label(1.0, 2e-5, 0.1)),
    ]
    assert [r["df"] for r in res["summary"]["by_df"]] == [0.5, 1.0]
    for pt in case["points"]:
        assert sorted(pt["settings"]) == sorted([default, setting_label(1.0, 2e-5, 0.1), setting_label(0.5, 2e-5)])
        e = pt["settings"][setting_label(1.0, 2e-5, 0.1)]
        assert e["eps_ratio"] == pytest.approx(0.1, rel=1e-9) and e["eps_rel"] == 0.1
        assert pt["settings"][default]["eps_ratio"] == pytest.approx(0.01, rel=1e-9)
        # the df sweep keeps the study's relative eps
        assert pt["settings"][setting_label(0.5, 2e-5)]["eps_ratio"] == pytest.approx(0.01, rel=1e-9)
        assert pt["settings"][setting_label(1.0, 2e-5, 0.1)]["D"] != pt["settings"][default]["D"]
    # the stress test: eps / (df max|dF|) and the inertial numbers, no tolerance (nothing relaxes)
    for variants in case["stress_test"].values():
        assert [(v["knob"], v["value"]) for v in variants] == [
            ("eps_rel", 0.01),
            ("eps_rel", 0.1),
            ("inertial_tangent", 5e-4),
        ]
    k = next(iter(case["stress_test"]))
    pt = next(p for p in case["points"] if p["k"] == int(k))
    assert case["stress_test"][k][0]["D"] == pt["settings"][default]["D"]
    plot_all(res, tmp_path)
    assert (tmp_path / "eps.png").stat().st_size > 0 and (tmp_path / "stress_test.png").stat().st_size > 0


@pytest.mark.slow
def test_a_study_merged_from_parts_per_seed_is_the_study_run_at_once(both):
    import copy

    from worker.stability import merge_results

    whole = both["driven"]

    def part(seed):
        r = copy.deepcopy(whole)
        r["cases"] = [c for c in r["cases"] if c["seed"] == seed]
        r["params"]["study"]["seeds"] = [seed]
        return r

    merged = merge_results([part(2), part(1)])
    assert [(c["n"], c["seed"]) for c in merged["cases"]] == [(100, 1), (100, 2)]
    assert merged["params"]["study"]["seeds"] == [1, 2]
    assert merged["summary"]["by_size_seeds"] == whole["summary"]["by_size_seeds"]
    assert merged["summary"]["by_size"] == whole["summary"]["by_size"]
    # the parts must be one study: another setting is refused by name
    other = part(2)
    other["params"]["study"]["df"] = 0.5
    with pytest.raises(ValueError, match="study setting df"):
        merge_results([part(1), other])
    other = part(2)
    other["params"]["mu"] = 0.9
    with pytest.raises(ValueError, match="DEM parameter mu"):
        merge_results([part(1), other])
