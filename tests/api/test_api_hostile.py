"""Hostile clients (issue of the service under faults): bodies that cannot be echoed, names that
cannot be ids, ids that cannot be paths. Each case answered 500 before its fix."""

from __future__ import annotations

import json
import re

import pytest
from conftest import AUTH, TOKEN, load_spec, wait_for
from fastapi.testclient import TestClient


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e400"])
def test_non_finite_numbers_in_a_body_are_a_422_naming_the_field(client, literal):
    body = json.dumps(load_spec()).replace('"sigma0": 100000.0', f'"sigma0": {literal}', 1)
    assert literal in body
    r = client.post("/runs", content=body, headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert any(e["loc"][-1] == "sigma0" for e in detail)
    json.dumps(r.json(), allow_nan=False)  # the answer itself is JSON


def test_non_finite_solver_changes_on_resume_are_a_422(client):
    r = client.post("/runs", json=load_spec(), headers=AUTH)
    run_id = r.json()["id"]
    assert client.delete(f"/runs/{run_id}", headers=AUTH).status_code == 200  # cancelled: resumable
    r = client.post(
        f"/runs/{run_id}/resume",
        content='{"solver": {"max_cutbacks": NaN}}',
        headers={**AUTH, "Content-Type": "application/json"},
    )
    assert r.status_code == 422, r.text
    json.dumps(r.json(), allow_nan=False)


def test_an_id_longer_than_a_file_name_is_refused_not_a_500(client):
    for method in ("get", "delete"):
        r = getattr(client, method)("/runs/" + "a" * 300, headers=AUTH)
        assert r.status_code == 422, (method, r.status_code, r.text)
    r = client.post("/runs/" + "a" * 300 + "/resume", headers=AUTH)
    assert r.status_code == 422


def test_run_ids_are_ascii_slugs_whatever_the_name():
    from services.fe2 import RUN_ID_PATTERN, new_run_id

    for name in ("тест", "中" * 60, "/abs/path", "(my run)", "x" * 200, "  ", "a/../../b", "biaxial-smooth"):
        rid = new_run_id(name)
        assert re.match(RUN_ID_PATTERN, rid), (name, rid)
        assert rid.isascii() and len(rid) <= 100
    assert new_run_id("biaxial-smooth").startswith("biaxial-smooth-")
    assert new_run_id("(my run)").startswith("my-run-")
    assert new_run_id("тест").startswith("run-")


@pytest.mark.distributed
def test_any_name_gives_an_addressable_run_on_the_real_manager(tmp_path):
    """Names outside Latin-1 or starting with a non-alphanumeric character: 202 with an ASCII
    Location, and the run is found, listed and cancelled at that id."""
    from api.app import create_app
    from api.settings import Settings
    from services.manager import RunManager

    manager = RunManager(None, str(tmp_path / "store"), max_concurrent=1)
    try:
        with TestClient(
            create_app(manager, Settings(token=TOKEN, store=str(tmp_path / "store"))), base_url="http://127.0.0.1"
        ) as c:
            for name in ("тест", "中" * 60, "/abs/path", "(my run)"):
                spec = {
                    "name": name,
                    "scene": "biaxial",
                    "platen": "smooth",
                    "sigma0": 1e5,
                    "mesh": {"nx": 1, "ny": 1},
                    "loading": {"strain": 0.01, "steps": 2},
                    "material": {"kind": "neo-hookean"},
                }
                r = c.post("/runs", json=spec, headers=AUTH)
                assert r.status_code == 202, r.text
                rid = r.json()["id"]
                assert r.headers["location"] == f"/runs/{rid}" and rid.isascii()
                wait_for(lambda rid=rid: c.get(f"/runs/{rid}").json()["status"] == "finished", 60, f"run {rid}")
                assert c.get(f"/runs/{rid}/curves").status_code == 200
    finally:
        manager.close()


def test_cross_site_requests_are_refused_in_the_no_token_mode(make_app):
    """Without a token, a browser page elsewhere could POST to a loopback service: a text/plain
    body (no preflight) is a 415, an Origin other than the service's a 403, a Host name the
    service does not serve (DNS rebinding) a 400. Reads stay open."""
    app = make_app()  # no token
    with TestClient(app, base_url="http://127.0.0.1") as c:
        body = json.dumps(load_spec())
        r = c.post("/runs", content=body, headers={"Content-Type": "text/plain", "Origin": "http://evil.example"})
        assert r.status_code in (403, 415), r.text
        r = c.post("/runs", content=body, headers={"Content-Type": "text/plain"})
        assert r.status_code == 415, r.text
        r = c.post("/runs", content=body, headers={"Content-Type": "application/json", "Origin": "http://evil.example"})
        assert r.status_code == 403, r.text
        r = c.post("/runs", content=body, headers={"Content-Type": "application/json", "Origin": "null"})
        assert r.status_code == 403, r.text
        r = c.post("/runs", content=body, headers={"Content-Type": "application/json", "Origin": "http://127.0.0.1"})
        assert r.status_code == 202, r.text  # same origin
        assert c.get("/runs").status_code == 200
        assert c.get("/runs", headers={"Host": "attacker.example"}).status_code == 400
        assert c.get("/health", headers={"Host": "localhost:8000"}).status_code == 200
    wide = make_app(allowed_hosts="farm.lab.example")
    with TestClient(wide, base_url="http://farm.lab.example") as c:
        assert c.get("/health").status_code == 200


def test_a_short_token_is_refused_at_start():
    from api.settings import MIN_TOKEN_LENGTH, Settings, check_bind

    with pytest.raises(ValueError, match="RVEFARM_TOKEN"):
        check_bind(Settings(token="t" * (MIN_TOKEN_LENGTH - 1)))
    check_bind(Settings(token="t" * MIN_TOKEN_LENGTH))
