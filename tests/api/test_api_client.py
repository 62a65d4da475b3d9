"""The Python client (api.client) against a real ``rvefarm serve`` on loopback: submit a scene as
a dict and as a SceneSpec, wait with the progress bar, fetch curves, det Q, fields and a
dataset, and the service's refusals as ApiError."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from conftest import ROOT, TOKEN, free_port, load_spec, rvefarm_argv, uninterrupted_curves, wait_http_ok

from api.client import ApiError, Client, _scene_dict


@pytest.fixture(scope="module")
def serve(tmp_path_factory):
    from conftest import Processes

    tmp = tmp_path_factory.mktemp("client")
    procs = Processes(tmp)
    port = free_port()
    try:
        proc = procs.start(
            "serve",
            rvefarm_argv("serve", "--port", str(port), "--workers", "1", "--store", str(tmp / "store")),
            env={"RVEFARM_TOKEN": TOKEN},
        )
        base = f"http://127.0.0.1:{port}"
        wait_http_ok(f"{base}/health", 90, "rvefarm serve's /health", procs, proc)
        yield base
    finally:
        procs.stop_all()


def test_a_scene_file_a_dict_and_a_spec_are_the_same_body():
    from macro.spec import parse_scene

    path = ROOT / "scenes" / "shear-small.toml"
    with open(path, "rb") as fh:
        raw = tomllib.load(fh)
    assert _scene_dict(path) == raw == _scene_dict(str(path))
    spec = parse_scene(raw)
    assert parse_scene(_scene_dict(spec)) == spec
    with pytest.raises(TypeError, match="scene: a TOML file path, a dict or a SceneSpec"):
        _scene_dict(42)


def test_submit_wait_and_fetch_through_the_client(serve):
    from macro.spec import parse_scene

    spec = load_spec("oedometer-small", steps=4)
    with Client(serve, token=TOKEN) as c:
        rid = c.submit(spec)
        info = c.wait(rid, timeout=120, poll=0.2)
        assert info["status"] == "finished" and info["progress"] == 1.0
        curves = c.curves(rid)
        ref = uninterrupted_curves(spec)
        for k in ("E", "sigma", "p", "q", "E_v"):
            np.testing.assert_array_equal(curves[k], np.asarray(ref[k], dtype=np.float64), err_msg=k)
        assert curves["twin"] is None  # no twin for an analytic material
        detq = c.detq(rid)
        assert detq["min"].shape == (len(detq["load"]), 4) and detq["unstable"].dtype == bool
        f = c.fields(rid)
        assert f["step"] == 4 and f["u"].shape == (f["X"].shape[0], 2)
        top = np.isclose(f["X"][:, 1], f["X"][:, 1].max())
        assert f["u"][top, 1].mean() == pytest.approx(curves["displacement"][-1], rel=1e-12)
        np.testing.assert_allclose(f["gauss"]["detq_normalised"], detq["min"][-1] / detq["min"][0])
        f0 = c.fields(rid, step=0)
        assert f0["step"] == 0 and np.all(f0["u"] == 0.0)
        # a SceneSpec as the scene
        rid2 = c.submit(parse_scene(load_spec("shear-small", steps=2)))
        assert c.wait(rid2, timeout=120, poll=0.2, progress=False)["status"] == "finished"
        assert rid2 in {r["id"] for r in c.runs()}
        # pages, newest first, and the status filter, through the query
        assert [r["id"] for r in c.runs(order="-created", limit=1)] == [rid2]
        assert {r["id"] for r in c.runs(status=["finished", "failed"])} >= {rid, rid2}
        assert c.runs(status="queued") == [] and c.runs(offset=10**6) == []


def test_the_dataset_holds_the_curves_and_det_q(serve):
    pytest.importorskip("xarray")
    spec = load_spec("oedometer-small", steps=3)
    with Client(serve, token=TOKEN) as c:
        rid = c.submit(spec)
        c.wait(rid, timeout=120, poll=0.2, progress=False)
        ds = c.dataset(rid)
        curves, detq = c.curves(rid), c.detq(rid)
    assert ds.sizes["step"] == 4 and ds["sigma"].dims == ("step", "i", "j")
    np.testing.assert_array_equal(ds["q"].values, curves["q"])
    np.testing.assert_array_equal(ds["detq_min"].values[np.asarray(detq["steps"], dtype=int)], detq["min"])


def test_refusals_come_back_as_api_errors(serve):
    bad = load_spec("oedometer-small")
    bad["loading"]["steps"] = 0
    with Client(serve, token=TOKEN) as c:
        with pytest.raises(ApiError) as e:
            c.submit(bad)
        assert e.value.status == 422 and "loading" in str(e.value.detail)
        rid = c.submit(load_spec("oedometer-small", steps=2))
        c.wait(rid, timeout=120, poll=0.2, progress=False)
        with pytest.raises(ApiError) as e:
            c.fields(rid, step=9)
        assert e.value.status == 422 and "outside the run's committed steps 0..2" in str(e.value.detail)
        with pytest.raises(ApiError) as e:
            c.run("no-such-run")
        assert e.value.status == 404
    with Client(serve, token="") as anonymous:  # reads are open, writes need the token
        assert anonymous.run(rid)["status"] == "finished"
        with pytest.raises(ApiError) as e:
            anonymous.submit(load_spec("oedometer-small", steps=2))
        assert e.value.status == 401
