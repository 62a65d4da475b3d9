"""The micro-scale stability study (paper section 4) on a tiny cell: structure, bookkeeping, bits."""

import json

import numpy as np
import pytest

from worker import acoustic, gauss, rve
from worker.params import DemParams
from worker.stability import (
    StudySettings,
    classify_points,
    count_unstable,
    element_path,
    estimate_wall_time,
    fabric,
    point_indices,
    run_study,
    setting_label,
    summarise,
)

TINY = dict(
    strain=0.01,
    dE=2e-3,
    points=3,
    sizes=(100,),
    sweep_n=100,
    df_list=(1.0,),
    df_list_eps=2e-6,
    eps_list=(2e-3,),
    eps_list_df=0.01,
    stress_eps=(2e-6,),
    stress_inertial=(5e-4,),
    stress_tol=(1e-6,),
)


@pytest.fixture(scope="module")
def tiny(prepared):
    study = StudySettings(**TINY)
    from worker.params import DemParams

    res = run_study(study, DemParams(), get_sample=lambda p: (prepared(p.n, p.seed), None))
    return study, res


@pytest.mark.slow
def test_result_structure_and_counts(tiny):
    study, res = tiny
    json.dumps(res)  # plain JSON
    assert res["kind"] == "stability" and res["test"] == "biaxial"
    assert res["params"]["study"]["dE"] == 2e-3 and res["params"]["kappa"]["value"] == 1000.0
    assert {"E", "sigma", "p", "q", "E_v", "phi", "z"} <= set(res["curves"][0])
    assert len(res["curves"]) == study.increments + 1 == 6
    assert res["dem_steps"] > 0 and res["wall_time_s"] > 0
    (case,) = res["cases"]
    labels = [setting_label(0.01, 2e-5), setting_label(1.0, 2e-6), setting_label(0.01, 2e-3)]
    assert case["settings"] == labels
    assert [pt["k"] for pt in case["points"]] == point_indices(5, 3) == [0, 2, 4]
    for pt in case["points"]:
        assert {"strain", "stress", "base", "settings", "condensed"} <= set(pt)
        assert {"z", "z_nr", "sliding_fraction", "fabric", "collapsed", "p"} <= set(pt["base"])
        for lab in labels:
            s = pt["settings"][lab]
            assert np.array(s["D"]).shape == (2, 2, 2, 2)
            assert {"min", "theta", "angle_to_major", "unstable", "unstable_rigid", "normalised", "relative"} <= set(
                s["detq"]
            )
    for lab in labels:
        assert case["unstable"][lab] == sum(pt["settings"][lab]["detq"]["unstable"] for pt in case["points"])
    assert case["collapsed"] == sum(pt["base"]["collapsed"] for pt in case["points"])
    assert res["summary"]["by_df"][0]["unstable"] == case["unstable"][labels[1]]
    assert res["summary"]["by_eps"][0]["unstable_rigid"] == case["unstable_rigid"][labels[2]]
    assert res["summary"]["by_size"] == [
        {
            "n": 100,
            "seed": 1,
            "inv_sqrt_n": 0.1,
            "unstable": case["unstable"][labels[0]],
            "unstable_rigid": case["unstable_rigid"][labels[0]],
            "collapsed": case["collapsed"],
        }
    ]
    # the summary is a pure function of the stored points
    again = summarise(json.loads(json.dumps(res)))
    assert again["summary"] == res["summary"]
    # stress test at the first point and at the one nearest the peak of q/p
    st = case["stress_test"]
    assert "0" in st and all(len(v) == 3 for v in st.values())
    assert {v["knob"] for v in st["0"]} == {"eps", "inertial_tangent", "tol"}


def test_eps_ratio_and_stable_start(tiny):
    study, res = tiny
    case = res["cases"][0]
    pt = case["points"][0]
    inc = np.max(np.abs(np.array(pt["F_next"]) - np.array(pt["F"])))
    s = pt["settings"][setting_label(0.01, 2e-5)]
    assert s["eps_ratio"] == pytest.approx(2e-5 / (0.01 * inc), rel=1e-12)
    assert not s["fallback_used"]
    # the first point is stable; the condensed tangent (of the relaxed, all-sticking network) is
    # stable everywhere and stiffer than the perturbation tangent, whose variation run slides
    # contacts: after one increment dE = 2e-3 the sample is no longer elastic (q/p ~ 0.3)
    assert not s["detq"]["unstable"] and s["detq"]["normalised"] == 1.0
    assert all(p["condensed"]["detq"]["min"] > 0 for p in case["points"])
    Dc = np.array(pt["condensed"]["D"])
    D = np.array(s["D"])
    assert D[0, 0, 0, 0] < Dc[0, 0, 0, 0] and D[1, 1, 1, 1] < Dc[1, 1, 1, 1]


def test_points_reproduce_evaluate_point_bits(tiny, prepared):
    study, res = tiny
    k = 2
    path = element_path(prepared(100), study.test, study.strain, study.dE, {k})
    assert path["curves"][k]["sigma"] == res["cases"][0]["points"][1]["stress"]
    opts = gauss.GaussOptions(
        df=study.df,
        eps=study.eps,
        inertial_iter=study.inertial_iter,
        inertial_tangent=study.inertial_tangent,
        tol=1e-5,
        fallback_direction=((0, 0), (0, -1)),
        fallback_floor=0.01 * study.dE,
    )
    r = gauss.evaluate_point("dem", path["states"][k], path["F"][k], path["F"][k + 1], opts)
    D = np.array(res["cases"][0]["points"][1]["settings"][setting_label(study.df, study.eps)]["D"])
    assert r.D.tobytes() == D.tobytes()
    ac = acoustic.min_detq(r.D, r.base.F, r.base.sigma)
    assert ac.min == res["cases"][0]["points"][1]["settings"][setting_label(study.df, study.eps)]["detq"]["min"]


def test_collapsed_base_states_are_counted_apart():
    def point(p, unstable):
        d = {"detq": {"unstable": unstable}}
        return {
            "base": {"sigma": [[-p, 0.0], [0.0, -p]]},
            "settings": {"a": d},
            "condensed": {"detq": {"unstable": unstable}},
        }

    pts = [point(1e5, False), point(1e5, True), point(5e3, True)]
    classify_points(pts, 1e5, 0.1)
    assert [pt["base"]["collapsed"] for pt in pts] == [False, False, True]
    assert count_unstable(pts) == {"a": 2, "condensed": 2}
    assert count_unstable(pts, "unstable_rigid") == {"a": 1, "condensed": 1}


@pytest.mark.parametrize("spacing_y,expect", [(2.0, (0.5, 0.5, 32)), (3.0, (1.0, 0.0, 16))])
def test_fabric_of_square_lattices(spacing_y, expect):
    # 4 x 4 equal discs (radius r) overlapping by d along x; along y they touch too (spacing
    # 2r - d: every disc has 4 contacts, phi = I/2) or are 3r apart (chains along x only:
    # phi = diag(1, 0), anisotropy 2 along x). One contact per pair in the periodic cell.
    r, d = 1e-3, 1e-6
    sy = 2 * r - d if spacing_y == 2.0 else spacing_y * r
    xs, ys = (np.arange(4) + 0.5) * (2 * r - d), (np.arange(4) + 0.5) * sy
    x = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    st = rve.make_state(x, np.full(16, r), np.diag([4 * (2 * r - d), 4 * sy]), DemParams(n=16))
    fb = fabric(st)
    phi_xx, phi_yy, contacts = expect
    np.testing.assert_allclose(fb["tensor"], [[phi_xx, 0.0], [0.0, phi_yy]], atol=1e-12)
    assert fb["anisotropy"] == pytest.approx(2.0 * abs(phi_xx - phi_yy), abs=1e-12)
    assert fb["contacts"] == contacts
    if phi_xx > phi_yy:
        assert fb["angle"] == pytest.approx(0.0, abs=1e-12)


def test_fabric_of_isotropic_sample(prepared):
    # a prepared isotropic sample at N = 400: anisotropy measured 0.023, 0.022, 0.050, 0.063 for
    # seeds 1-4 (sampling noise of ~790 contacts, ~2/sqrt(790) = 0.07); 784-807 contacts
    fb = fabric(prepared(400))
    assert fb["anisotropy"] < 0.1 and fb["contacts"] > 700


def test_estimate_wall_time(tiny):
    study, res = tiny
    est = estimate_wall_time(res, StudySettings())
    assert est["total_s"] > 0 and len(est["per_case"]) == 4
    assert est["fit"]["sizes_measured"] == [100]


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(test="triaxial"), "test"),
        (dict(strain=0.01, dE=3e-3), "dE"),
        (dict(points=0), "points"),
        (dict(sizes=()), "sizes"),
        (dict(df_list=(0.1, -1.0)), "df_list"),
        (dict(eps=0.0), "eps"),
        (dict(tol=-1.0), "tol"),
        (dict(sweep_n=1), "sweep_n"),
        (dict(collapse_p=0.0), "collapse_p"),
        (dict(relax_fire="yes"), "relax_fire"),
        (dict(relax_fire=1), "relax_fire"),
    ],
)
def test_bad_settings_name_the_field(kw, field):
    with pytest.raises(ValueError, match=field):
        StudySettings(**kw)


@pytest.mark.slow
def test_interrupted_study_resumes_with_same_bits(tiny, tmp_path, prepared):
    import dataclasses

    """A study killed part way keeps its finished pieces; the rerun reads them back, computes only
    the rest, and ends with the points (D, det Q, base states, step counts) of an uninterrupted run."""
    study, ref = tiny
    from worker.params import DemParams

    class Killed(Exception):
        pass

    calls = {"n": 0}

    def dying(stage, i, total):
        if stage.endswith("tangents"):
            calls["n"] += 1
            if calls["n"] == 5:  # after the first pass and part of the second
                raise Killed

    parts = tmp_path / "parts"
    get = lambda p: (prepared(p.n, p.seed), None)  # noqa: E731
    with pytest.raises(Killed):
        run_study(study, DemParams(), get_sample=get, progress=dying, cache_dir=parts)
    n_parts = len(list(parts.glob("*.json")))
    assert n_parts >= 3 and not list(parts.glob("*.tmp*"))
    res = run_study(study, DemParams(), get_sample=get, cache_dir=parts)
    assert res["cache"]["entries_read"] == n_parts
    assert res["cache"]["entries_written"] == len(list(parts.glob("*.json"))) - n_parts > 0

    # wall times of the reused pieces are the ones measured when they ran; the rest is recomputed,
    # so compare everything but the times
    def no_times(x):
        if isinstance(x, dict):
            return {k: no_times(v) for k, v in x.items() if k not in ("wall_time_s", "wall_time_this_run_s", "costs")}
        if isinstance(x, list):
            return [no_times(v) for v in x]
        return x

    assert no_times(res["cases"]) == no_times(ref["cases"])
    assert res["summary"] == ref["summary"]
    # a third run computes nothing
    again = run_study(study, DemParams(), get_sample=get, cache_dir=parts)
    assert again["cache"]["entries_written"] == 0
    # the size sweep alone (no df / eps sweeps, no stress test) is read from the same pieces
    sizes_only = dataclasses.replace(study, sweeps=False, stress=False)
    assert sizes_only.sweep_settings() == []
    sub = run_study(sizes_only, DemParams(), get_sample=get, cache_dir=parts)
    assert sub["cache"]["entries_written"] == 0
    assert sub["cases"][0]["settings"] == [setting_label(study.df, study.eps)]
    assert sub["summary"]["by_df"] == [] and sub["summary"]["by_eps"] == []
    assert no_times(sub["cases"][0]["points"]) == no_times(
        [
            {**pt, "settings": {k: v for k, v in pt["settings"].items() if k == setting_label(study.df, study.eps)}}
            for pt in ref["cases"][0]["points"]
        ]
    )
    # points taken from the last one back (a second process sharing the cache) give the same points
    rev = run_study(sizes_only, DemParams(), get_sample=get, cache_dir=tmp_path / "parts-rev", reverse_points=True)
    assert rev["cache"]["entries_written"] > 0
    assert no_times(rev["cases"][0]["points"]) == no_times(sub["cases"][0]["points"])
    # the same for the sweeps and the stress test, which a reversed process takes from the end
    rev_full = run_study(study, DemParams(), get_sample=get, cache_dir=tmp_path / "parts-rev-full", reverse_points=True)
    assert rev_full["cache"]["entries_written"] == len(list(parts.glob("*.json")))
    assert no_times(rev_full["cases"]) == no_times(ref["cases"])
    # another tangent inertial number is another study: nothing is reused
    other = dataclasses.replace(study, inertial_tangent=2 * study.inertial_tangent, stress=False, points=1)
    res2 = run_study(other, DemParams(), get_sample=get, cache_dir=parts)
    assert res2["cache"]["entries_read"] == 0


@pytest.mark.slow
def test_command_line(tmp_path, sample_cache, prepared):
    from api.cli import main

    prepared(100)  # makes sure the cached sample exists in sample_cache
    out = tmp_path / "stab"
    rc = main(
        [
            "stability",
            "--protocol",
            "relaxed",
            "--sizes",
            "100",
            "--strain",
            "0.004",
            "--de",
            "2e-3",
            "--points",
            "2",
            "--df-list",
            "0.01",
            "--df-list-eps",
            "2e-5",
            "--eps-list",
            "2e-5",
            "--stress-eps",
            "2e-6",
            "--stress-inertial",
            "5e-4",
            "--stress-tol",
            "1e-6",
            "--sample-cache",
            str(sample_cache),
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert rc == 0
    res = json.loads((out / "result.json").read_text())
    assert res["kind"] == "stability" and res["cases"][0]["settings"] == [setting_label(0.01, 2e-5)]
    for name in ("stress_strain", "size", "df", "eps", "detq", "stress_test"):
        assert (out / f"{name}.png").stat().st_size > 1000
    assert main(["stability", "--estimate-from", str(out / "result.json"), "--sizes", "400", "1024"]) == 0
    (out / "size.png").unlink()
    assert main(["stability", "--replot", str(out / "result.json")]) == 0
    assert (out / "size.png").exists()
    assert main(["stability", "--sizes", "100", "--points", "0", "--out", str(out)]) == 2


def test_pieces_are_named_by_their_sample_and_settings():
    """A piece of the study is found again only for the same sample (its preparation key: protocol,
    code, parameters) and settings. The pieces committed in docs/ (docs/stability.md section 4.2)
    were computed on samples of the earlier preparation protocol: a rerun of their command does not
    take them; settings added later (relax_damping, relax_fire) enter the name only when set."""
    import tarfile
    from pathlib import Path

    from api.cli import build_parser
    from api.commands.stability import params_from_args, study_from_args
    from worker.stability import PartCache

    archive = Path(__file__).resolve().parents[2] / "docs/stability/full/biaxial-3025-parts.tar.gz"
    with tarfile.open(archive) as tf:
        names = [Path(m).name for m in tf.getnames() if m.endswith(".json")]
    args = build_parser().parse_args(
        ["stability", "biaxial", "--protocol", "relaxed", "--sizes", "3025", "--points", "11"]
    )
    params, study = params_from_args(args), study_from_args(args)
    tol = params.tol if study.tol is None else study.tol
    fp = PartCache.fingerprint(params.replace(n=3025, seed=1), study, tol)
    assert len(names) > 200 and not any(n.startswith(f"{fp}-") for n in names)
    assert PartCache.fingerprint(params.replace(n=3025, seed=1), study, tol) == fp  # stable
    assert PartCache.fingerprint(params.replace(n=3025, seed=1, kappa=2000.0), study, tol) != fp  # another sample
    # a run-only parameter that the preparation leaves out still names the pieces (their numbers change)
    assert PartCache.fingerprint(params.replace(n=3025, seed=1, mu=0.3), study, tol) != fp
    damped = study_from_args(
        build_parser().parse_args(
            ["stability", "biaxial", "--protocol", "relaxed", "--sizes", "3025", "--relax-damping", "0.7"]
        )
    )
    assert PartCache.fingerprint(params.replace(n=3025, seed=1, relax_damping=0.7), damped, tol) != fp
    fire = study_from_args(
        build_parser().parse_args(
            ["stability", "biaxial", "--protocol", "relaxed", "--sizes", "3025", "--points", "11", "--relax-fire"]
        )
    )
    assert fire.relax_fire and not study.relax_fire
    assert PartCache.fingerprint(params.replace(n=3025, seed=1), fire, tol) != fp


def test_relax_fire_reaches_every_gauss_point_run_of_the_study():
    """--relax-fire is passed to the options of every base and tangent run (the runs' own
    behaviour with it: tests/worker/test_relax_fire.py)."""
    from worker.stability import _opts

    plain, fire = StudySettings(), StudySettings(relax_fire=True)
    assert not _opts(plain, 1e-5, 0.01, 2e-5).relax_fire
    assert _opts(fire, 1e-5, 0.01, 2e-5).relax_fire
    assert _opts(fire, 1e-6, 0.01, 2e-6, inertial_tangent=5e-4, inertial_iter=5e-3).relax_fire
