"""The OpenAPI schema fuzzed with schemathesis: no 500 on any generated input, and every answer
conforms to the documented schema (status codes, response bodies, content types, ``Allow``), and
schema-violating bodies are refused. The stub run manager is used: fuzzing starts no real run.

One default check is left out: ``positive_data_acceptance`` (schema-valid bodies must be accepted).
The scene spec has cross-field rules that JSON schema cannot state (``solver.floor_tol >=
solver.tol``, ``platen`` only for oedometer and biaxial, ``loading.strain < 1`` in compression) and
size limits from the settings, so a schema-valid body may rightly get 422.

Bounded: a fixed number of examples per operation, derandomized, so it runs in well under a minute.
"""

from __future__ import annotations

import pytest
import schemathesis  # noqa: E402 - a test dependency (pip install -e ".[test]"): missing, it fails
from conftest import AUTH, TOKEN  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.checks import not_a_server_error, positive_data_acceptance  # noqa: E402
from stub_manager import StubManager  # noqa: E402

from api.app import create_app  # noqa: E402
from api.settings import Settings  # noqa: E402

pytestmark = pytest.mark.slow  # a fuzzing campaign of some minutes (docs/testing.md)

MAX_EXAMPLES = 30

# schemathesis's ASGI client sends Host: testserver (allowed here, as a deployment would list its name)
app = create_app(StubManager(step_s=0.01), Settings(token=TOKEN, allowed_hosts="testserver"))
schema = schemathesis.openapi.from_asgi("/openapi.json", app)


@schema.parametrize()
@settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_no_server_error_and_schema_conformance(case):
    case.call_and_validate(headers=AUTH, excluded_checks=[positive_data_acceptance])


@schema.parametrize()
@settings(max_examples=10, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_no_server_error_without_the_token(case):
    response = case.call()
    case.validate_response(response, checks=[not_a_server_error])
    if case.method.upper() in ("POST", "DELETE") and case.method.upper() == case.operation.method.upper():
        # 401 (no token), 413 (too large) or 415 (not JSON: refused before the token is looked at)
        assert response.status_code in (401, 413, 415), response.text
