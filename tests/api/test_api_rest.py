"""The REST API on the stub run manager: the whole flow, errors, auth, limits, settings."""

from __future__ import annotations

import copy

import pytest
from conftest import AUTH, TOKEN, wait_for
from fastapi.testclient import TestClient
from stub_manager import StubManager

from api.deps import get_manager, get_settings
from api.settings import Settings, check_bind, is_loopback


def finished(client, run_id):
    r = client.get(f"/runs/{run_id}")
    assert r.status_code == 200
    return r.json() if r.json()["status"] == "finished" else None


def test_fields_of_a_committed_step_and_their_refusals(client, spec):
    run_id = client.post("/runs", json=spec, headers=AUTH).json()["id"]
    wait_for(lambda: finished(client, run_id), 10, "the stub run to finish", 0.02)
    steps = spec["loading"]["steps"]
    last = client.get(f"/runs/{run_id}/fields")
    assert last.status_code == 200, last.text
    f = last.json()
    assert f["id"] == run_id and f["step"] == steps and f["steps"] == steps + 1
    n_el = spec["mesh"]["nx"] * spec["mesh"]["ny"]
    assert len(f["connectivity"]) == n_el and len(f["gauss"]["X"]) == 4 * n_el and len(f["u"]) == len(f["X"])
    assert client.get(f"/runs/{run_id}/fields", params={"step": 0}).json()["strain"] == 0.0
    r = client.get(f"/runs/{run_id}/fields", params={"step": steps + 1})
    assert r.status_code == 422 and f"committed steps 0..{steps}" in r.json()["detail"]
    assert client.get(f"/runs/{run_id}/fields", params={"step": -1}).status_code == 422
    assert client.get("/runs/no-such-run/fields").status_code == 404


def test_a_gauss_points_cell_and_its_refusals(client, spec):
    run_id = client.post("/runs", json=spec, headers=AUTH).json()["id"]
    wait_for(lambda: finished(client, run_id), 10, "the stub run to finish", 0.02)
    r = client.get(f"/runs/{run_id}/cell", params={"gauss_point": 1, "step": 2})
    assert r.status_code == 200, r.text
    c = r.json()
    assert c["gauss_point"] == 1 and c["step"] == 2 and len(c["a"]) == len(c["b"]) == len(c["fn"]) > 0
    assert len(c["x"]) == len(c["radius"]) and len(c["h"]) == 2
    r = client.get(f"/runs/{run_id}/cell", params={"gauss_point": 99})
    assert r.status_code == 422 and "gauss_point: 99" in r.json()["detail"]
    assert client.get(f"/runs/{run_id}/cell").status_code == 422  # gauss_point is required
    assert client.get("/runs/no-such-run/cell", params={"gauss_point": 0}).status_code == 404


def test_flow_submit_poll_detq_curves(client, spec):
    r = client.post("/runs", json=spec, headers=AUTH)
    assert r.status_code == 202, r.text
    run_id = r.json()["id"]
    assert r.headers["location"] == f"/runs/{run_id}"

    listed = client.get("/runs").json()["runs"]
    assert [x["id"] for x in listed] == [run_id]
    assert listed[0]["status"] in ("queued", "running", "finished")

    info = wait_for(lambda: finished(client, run_id), 10, "the stub run to finish", 0.02)
    assert info["step"] == info["steps"] == spec["loading"]["steps"]
    assert info["progress"] == 1.0 and info["error"] is None
    assert info["tasks_done"] == info["tasks_submitted"] > 0

    detq = client.get(f"/runs/{run_id}/detq").json()
    steps, n_gp = spec["loading"]["steps"], 4 * spec["mesh"]["nx"] * spec["mesh"]["ny"]
    assert detq["id"] == run_id
    assert len(detq["load"]) == len(detq["min"]) == len(detq["unstable"]) == steps + 1
    assert all(len(row) == n_gp for row in detq["min"])
    assert any(detq["unstable"][-1]) and not any(detq["unstable"][0])
    assert detq["noise_band"] == pytest.approx(1e-3)

    curves = client.get(f"/runs/{run_id}/curves").json()
    assert set(curves["curves"]) >= {"E", "sigma", "p", "q", "E_v"}
    assert len(curves["curves"]["sigma"]) == steps + 1
    assert curves["twin"] is None  # neo-hookean: no direct-DEM twin


def test_runs_are_listed_in_pages_filtered_by_status_and_ordered_by_creation(make_app, spec):
    """GET /runs with no query lists every run, in id order (as before pages existed); pages of it
    tile the listing with no run lost or repeated; the status filter and the order by creation
    time are checked against the runs' own statuses and creation times."""
    with TestClient(make_app(StubManager(step_s=0.0)), base_url="http://127.0.0.1") as c:
        made = []
        for k in range(7):
            spec["name"] = f"fail-{k}" if k % 3 == 0 else f"ok-{k}"  # the stub fails "fail*" runs
            made.append(c.post("/runs", json=spec).json()["id"])
        info = {i: c.get(f"/runs/{i}").json() for i in made}
        assert sorted(x["status"] for x in info.values()) == ["failed"] * 3 + ["finished"] * 4

        whole = c.get("/runs").json()
        assert [r["id"] for r in whole["runs"]] == sorted(made)
        assert (whole["total"], whole["offset"], whole["limit"]) == (7, 0, None)
        pages = [c.get("/runs", params={"offset": o, "limit": 3}).json() for o in (0, 3, 6)]
        assert [len(p["runs"]) for p in pages] == [3, 3, 1] and all(p["total"] == 7 for p in pages)
        assert [r["id"] for p in pages for r in p["runs"]] == sorted(made)
        assert c.get("/runs", params={"offset": 7}).json()["runs"] == []

        newest = c.get("/runs", params={"order": "-created"}).json()["runs"]
        by_time = sorted(made, key=lambda i: (-info[i]["created"], i))
        assert [r["id"] for r in newest] == by_time
        oldest = c.get("/runs", params={"order": "created", "limit": 2}).json()
        assert [r["id"] for r in oldest["runs"]] == by_time[::-1][:2]

        failed = c.get("/runs", params={"status": "failed"}).json()
        assert failed["total"] == 3 and {r["id"] for r in failed["runs"]} == {
            i for i in made if info[i]["name"].startswith("fail")
        }
        both = c.get("/runs", params=[("status", "failed"), ("status", "finished"), ("limit", 5)]).json()
        assert both["total"] == 7 and len(both["runs"]) == 5
        assert c.get("/runs", params={"status": "queued"}).json() == {
            "runs": [],
            "total": 0,
            "offset": 0,
            "limit": None,
        }


@pytest.mark.parametrize(
    "params, field",
    [
        ({"status": "done"}, "status"),
        ({"order": "newest"}, "order"),
        ({"offset": -1}, "offset"),
        ({"limit": 0}, "limit"),
        ({"limit": 1001}, "limit"),
        ({"limit": "ten"}, "limit"),
    ],
)
def test_a_bad_listing_query_is_422_naming_the_field(client, params, field):
    r = client.get("/runs", params=params)
    assert r.status_code == 422, r.text
    assert any(d["loc"][-1] == field or d["loc"][-2:-1] == [field] for d in r.json()["detail"]), r.json()


def test_curves_twin_and_record_lists_are_columns(make_app, spec):
    class Records(StubManager):
        def curves(self, run_id):
            cols = super().curves(run_id)["curves"]
            n = len(cols["E"])
            return {"curves": [{k: v[i] for k, v in cols.items()} for i in range(n)], "twin": {"curves": cols}}

    with TestClient(make_app(Records(step_s=0.0)), base_url="http://127.0.0.1") as c:
        run_id = c.post("/runs", json=spec).json()["id"]
        out = c.get(f"/runs/{run_id}/curves").json()
    assert len(out["curves"]["E"]) == len(out["twin"]["E"]) == spec["loading"]["steps"] + 1


def test_non_finite_numbers_become_null(make_app, spec):
    class NaNs(StubManager):
        def detq(self, run_id):
            d = super().detq(run_id)
            d["min"][0][0] = float("nan")
            d["noise_band"] = float("inf")
            return d

    with TestClient(make_app(NaNs(step_s=0.0)), base_url="http://127.0.0.1") as c:
        run_id = c.post("/runs", json=spec).json()["id"]
        r = c.get(f"/runs/{run_id}/detq")
    assert r.status_code == 200
    assert r.json()["min"][0][0] is None and r.json()["noise_band"] is None


def test_cancel(make_app, spec):
    with TestClient(make_app(StubManager(step_s=10.0), token=TOKEN), base_url="http://127.0.0.1") as c:
        run_id = c.post("/runs", json=spec, headers=AUTH).json()["id"]
        assert c.delete(f"/runs/{run_id}").status_code == 401
        r = c.delete(f"/runs/{run_id}", headers=AUTH)
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
        assert c.get(f"/runs/{run_id}").json()["status"] == "cancelled"
        # idempotent on a cancelled run; detq and curves of what was committed stay readable
        assert c.delete(f"/runs/{run_id}", headers=AUTH).json()["status"] == "cancelled"
        assert c.get(f"/runs/{run_id}/detq").status_code == 200


def test_cancel_finished_run_is_a_conflict(make_app, spec):
    with TestClient(make_app(StubManager(step_s=0.0)), base_url="http://127.0.0.1") as c:
        run_id = c.post("/runs", json=spec).json()["id"]
        r = c.delete(f"/runs/{run_id}")
    assert r.status_code == 409 and "finished" in r.json()["detail"]


def test_failed_run_reports_its_error(make_app, spec):
    spec["name"] = "fail-on-purpose"
    with TestClient(make_app(StubManager(step_s=0.0)), base_url="http://127.0.0.1") as c:
        run_id = c.post("/runs", json=spec).json()["id"]
        info = c.get(f"/runs/{run_id}").json()
    assert info["status"] == "failed" and "diverged" in info["error"]


def test_resume_a_failed_run_with_solver_changes(make_app, spec):
    spec["name"] = "fail-then-resume"
    with TestClient(make_app(StubManager(step_s=0.0), token=TOKEN), base_url="http://127.0.0.1") as c:
        run_id = c.post("/runs", json=spec, headers=AUTH).json()["id"]
        assert c.get(f"/runs/{run_id}").json()["status"] == "failed"
        assert c.post(f"/runs/{run_id}/resume", json={"solver": {"max_cutbacks": 4}}).status_code == 401
        r = c.post(f"/runs/{run_id}/resume", json={"solver": {"max_cutbacks": 4}}, headers=AUTH)
        assert r.status_code == 202, r.text
        assert c.get(f"/runs/{run_id}").json()["status"] == "finished"
        # finished: nothing to resume; unknown: 404
        r = c.post(f"/runs/{run_id}/resume", headers=AUTH)
        assert r.status_code == 409 and "finished" in r.json()["detail"]
        assert c.post("/runs/nope/resume", headers=AUTH).status_code == 404


def test_resume_without_a_body_and_of_a_running_run(make_app, spec):
    with TestClient(make_app(StubManager(step_s=10.0), token=TOKEN), base_url="http://127.0.0.1") as c:
        run_id = c.post("/runs", json=spec, headers=AUTH).json()["id"]
        r = c.post(f"/runs/{run_id}/resume", headers=AUTH)
        assert r.status_code == 409 and "running" in r.json()["detail"]
        c.delete(f"/runs/{run_id}", headers=AUTH)
        r = c.post(f"/runs/{run_id}/resume", headers=AUTH)
        assert r.status_code == 202 and r.json()["status"] == "running"


@pytest.mark.parametrize(
    "body, loc",
    [
        ({"solver": {"max_cutbacks": "4"}}, ["body", "solver"]),  # the manager's refusals: strict types,
        ({"solver": {"frobnicate": 1}}, ["body", "solver"]),  # resumable options only
        ({"solver": {"max_cutbacks": [4]}}, ["body", "solver", "max_cutbacks"]),  # no JSON scalar
        ({"tangent": {}}, ["body", "tangent"]),
        ([1], ["body"]),
    ],
)
def test_resume_bad_body_is_422_naming_the_field(make_app, spec, body, loc):
    spec["name"] = "fail-then-resume"
    with TestClient(make_app(StubManager(step_s=0.0), token=TOKEN), base_url="http://127.0.0.1") as c:
        run_id = c.post("/runs", json=spec, headers=AUTH).json()["id"]
        r = c.post(f"/runs/{run_id}/resume", json=body, headers=AUTH)
        assert r.status_code == 422, r.text
        assert r.json()["detail"][0]["loc"][: len(loc)] == loc, r.json()
        assert c.get(f"/runs/{run_id}").json()["status"] == "failed"  # nothing resumed


@pytest.mark.parametrize("path", ["/runs/nope", "/runs/nope/detq", "/runs/nope/curves"])
def test_unknown_run_is_404(client, path):
    r = client.get(path)
    assert r.status_code == 404
    assert "nope" in r.json()["detail"]


def test_unknown_run_delete_is_404_with_token_401_without(client):
    assert client.delete("/runs/nope", headers=AUTH).status_code == 404
    assert client.delete("/runs/nope").status_code == 401


@pytest.mark.parametrize(
    "headers", [{}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN}, {"Authorization": f"Basic {TOKEN}"}]
)
def test_mutating_requests_need_the_token(client, spec, headers):
    r = client.post("/runs", json=spec, headers=headers)
    assert r.status_code == 401
    assert r.headers["www-authenticate"] == "Bearer"


def test_no_validation_detail_without_the_token(client):
    for body in ({"name": "x"}, "not json"):
        r = client.post(
            "/runs",
            content=body if isinstance(body, str) else None,
            json=None if isinstance(body, str) else body,
            headers={"Content-Type": "application/json"},
        )
        assert r.status_code == 401, r.text


def test_reads_are_open_with_a_token_configured(client):
    assert client.get("/runs").status_code == 200
    assert client.get("/health").json()["status"] == "ok"


def test_no_token_configured_means_no_auth(make_app, spec):
    with TestClient(make_app(), base_url="http://127.0.0.1") as c:
        assert c.post("/runs", json=spec).status_code == 202


def test_settings_swapped_through_dependency_overrides(make_app, spec):
    app = make_app()
    app.dependency_overrides[get_settings] = lambda: Settings(token="other", max_steps=5)
    with TestClient(app, base_url="http://127.0.0.1") as c:
        assert c.post("/runs", json=spec).status_code == 401
        r = c.post("/runs", json=spec, headers={"Authorization": "Bearer other"})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "loading", "steps"]


def test_manager_swapped_through_dependency_overrides(make_app, spec):
    app, other = make_app(), StubManager(step_s=0.0)
    app.dependency_overrides[get_manager] = lambda: other
    with TestClient(app, base_url="http://127.0.0.1") as c:
        c.post("/runs", json=spec)
    assert len(other.submitted) == 1


@pytest.mark.parametrize(
    "path,value,field,words",
    [
        (("mesh", "width"), -1.0, ["body", "mesh", "width"], "greater than 0"),
        (("scene",), "triaxial", ["body", "scene"], "oedometer"),
        (("loading", "steps"), "ten", ["body", "loading", "steps"], "integer"),
        (("loading", "steps"), "10", ["body", "loading", "steps"], "integer"),  # strict: no coercion
        (("loading", "steps"), True, ["body", "loading", "steps"], "integer"),
        (("sigma0",), "1e5", ["body", "sigma0"], "number"),
        (("loading", "bogus"), 1, ["body", "loading", "bogus"], "Extra inputs"),
        (("tangent", "method"), "secant", ["body", "tangent", "method"], "rate"),
    ],
)
def test_bad_spec_is_422_naming_the_field(client, spec, path, value, field, words):
    bad = copy.deepcopy(spec)
    node = bad
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    r = client.post("/runs", json=bad, headers=AUTH)
    assert r.status_code == 422, r.text
    errors = r.json()["detail"]
    assert any(e["loc"] == field and words in e["msg"] for e in errors), errors


def test_body_must_be_a_json_object(client):
    for raw in (b"{bad", b"[1, 2]", b"\x80", b""):
        r = client.post("/runs", content=raw, headers={**AUTH, "Content-Type": "application/json"})
        assert r.status_code == 422, (raw, r.text)
        assert r.json()["detail"][0]["loc"][0] == "body"


def test_missing_required_field_and_scene_rules(client, spec):
    bad = {k: v for k, v in spec.items() if k != "sigma0"}
    r = client.post("/runs", json=bad, headers=AUTH)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "sigma0"]
    bad = dict(spec, scene="shear")  # platen is not allowed on shear
    r = client.post("/runs", json=bad, headers=AUTH)
    assert r.status_code == 422 and "platen" in r.text


def test_manager_validation_error_is_422(client, spec):
    # the stub validates as the real manager does (services.fe2.validate), a DEM scene's
    # parameters included
    spec["material"]["kind"] = "dem"
    spec["material"]["dem"]["frobnicate"] = 1
    r = client.post("/runs", json=spec, headers=AUTH)
    assert r.status_code == 422, r.text
    assert "unknown DEM parameter 'frobnicate'" in r.json()["detail"][0]["msg"]


@pytest.mark.parametrize(
    "edit,field,bound",
    [
        (lambda s: s["material"]["dem"].update(n=10**9), ["body", "material", "dem", "n"], "max_discs"),
        (lambda s: s["mesh"].update(nx=500, ny=500), ["body", "mesh", "nx"], "max_elements"),
        (lambda s: s["loading"].update(steps=99999), ["body", "loading", "steps"], "max_steps"),
        (lambda s: s["material"].update(cells=64), ["body", "material", "cells"], "max_cells"),
        (
            lambda s: s["material"]["dem"].update(max_prep_steps=10**15),
            ["body", "material", "dem", "max_prep_steps"],
            "max_prep_steps",
        ),
        (
            lambda s: s["material"]["dem"].update(max_relax_steps=10**15),
            ["body", "material", "dem", "max_relax_steps"],
            "max_relax_steps",
        ),
        (
            lambda s: s.setdefault("tangent", {}).update(max_relax_steps=10**15),
            ["body", "tangent", "max_relax_steps"],
            "max_relax_steps",
        ),
        (lambda s: s["material"]["dem"].update(tol=1e-300), ["body", "material", "dem", "tol"], "min_dem_tol"),
        (lambda s: s.setdefault("tangent", {}).update(tol=1e-300), ["body", "tangent", "tol"], "min_dem_tol"),
        (
            lambda s: s.setdefault("tangent", {}).update(inertial_iter=1e-12),
            ["body", "tangent", "inertial_iter"],
            "min_inertial_number",
        ),
        (lambda s: s["solver"].update(max_iter=1000), ["body", "solver", "max_iter"], "max_newton_iter"),
        (lambda s: s["solver"].update(max_cutbacks=45), ["body", "solver", "max_cutbacks"], "max_cutbacks"),
    ],
)
def test_work_bounds_are_422_naming_field_and_bound(client, spec, edit, field, bound):
    # a DEM scene: every bound of services.limits applies (the DEM ones only to DEM scenes)
    spec["material"]["kind"] = "dem"
    edit(spec)
    r = client.post("/runs", json=spec, headers=AUTH)
    assert r.status_code == 422, r.text
    err = r.json()["detail"][0]
    assert err["loc"] == field and bound in err["msg"] and err["ctx"]["bound"] == bound


@pytest.mark.parametrize(
    "key,value,message",
    [
        ("max_relax_steps", "5", "DEM parameter max_relax_steps must be an integer, got '5'"),
        ("max_prep_steps", 2.5e6, "DEM parameter max_prep_steps must be an integer"),
        ("mu", True, "DEM parameter mu must be a number, got True"),
        ("attractive", 1, "DEM parameter attractive must be true or false"),
    ],
)
def test_dem_parameters_have_strict_types(client, spec, key, value, message):
    spec["material"]["kind"] = "dem"
    spec["material"]["dem"][key] = value
    r = client.post("/runs", json=spec, headers=AUTH)
    assert r.status_code == 422, r.text
    assert message in r.json()["detail"][0]["msg"]


def test_a_stiffness_that_is_not_finite_is_refused(client, spec):
    spec["material"]["kind"] = "dem"
    spec["sigma0"] = 1e308
    r = client.post("/runs", json=spec, headers=AUTH)
    assert r.status_code == 422, r.text
    assert "k_n = kappa sigma0 = inf that is not finite" in r.json()["detail"][0]["msg"]


def test_limits_are_settings(make_app, spec):
    spec["material"]["kind"] = "dem"
    spec["material"]["dem"]["n"] = 64
    with TestClient(make_app(max_discs=50), base_url="http://127.0.0.1") as c:
        r = c.post("/runs", json=spec)
    assert r.status_code == 422 and "max_discs = 50" in r.json()["detail"][0]["msg"]


def test_body_size_is_bounded(client, spec):
    spec["name"] = "x" * 100
    spec["material"]["dem"] = {f"k{i}": "y" * 100 for i in range(1000)}
    r = client.post("/runs", json=spec, headers=AUTH)
    assert r.status_code == 413 and "max_body_bytes" in r.json()["detail"]


def test_openapi_documents_the_api(client):
    schema = client.get("/openapi.json").json()
    paths = schema["paths"]
    assert set(paths) >= {"/runs", "/runs/{run_id}", "/runs/{run_id}/detq", "/runs/{run_id}/curves", "/health"}
    assert "202" in paths["/runs"]["post"]["responses"]
    assert "SceneSpec" in schema["components"]["schemas"]
    assert schema["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    assert "delete" in paths["/runs/{run_id}"]


def test_dashboard_and_its_scripts_are_served_by_the_package(client):
    page = client.get("/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    for src in ("/static/app.js", "/static/plot.js", "/static/style.css"):
        assert src in page.text
        assert client.get(src).status_code == 200
    assert "http://" not in page.text and "https://" not in page.text  # no CDN
    assert "script-src 'self'" in page.headers["content-security-policy"]


def test_info_has_no_secret(client):
    info = client.get("/info").json()
    assert info["token_required"] is True and TOKEN not in str(info)
    assert info["limits"]["max_discs"] > 0


def test_lifespan_closes_the_manager(make_app):
    m = StubManager()
    with TestClient(make_app(m), base_url="http://127.0.0.1"):
        assert not m.closed
    assert m.closed


def test_settings_from_env_and_bind_rule():
    s = Settings.from_env({"RVEFARM_TOKEN": "abc", "RVEFARM_MAX_DISCS": "123"}, port=9000)
    assert s.token_value == "abc" and s.max_discs == 123 and s.port == 9000
    assert "abc" not in repr(s)
    assert Settings.from_env({"RVEFARM_TOKEN": ""}).token_value is None
    with pytest.raises(ValueError, match="RVEFARM_MAX_DISCS"):
        Settings.from_env({"RVEFARM_MAX_DISCS": "many"})
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.0.2.1") and not is_loopback("example.org")
    check_bind(Settings(host="0.0.0.0", token="t" * 16))
    with pytest.raises(ValueError, match="RVEFARM_TOKEN"):
        check_bind(Settings(host="0.0.0.0"))
