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
    assert st.seeds == (4, 7) and st.protocol == "relaxed" and st.points == 20 and st.eps_relative is None
    assert st.df == 0.01
