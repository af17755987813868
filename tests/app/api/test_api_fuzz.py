"""Schemathesis over the app's own OpenAPI schema: no 5xx, responses as documented.

Runs in-process (ASGI) against the real app and service on a tiny trained model; few examples
per operation so that the file stays well under a minute.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance
from shapespace.app.api import create_app


@pytest.fixture(scope="module")
def fuzz_app(tmp_path_factory: pytest.TempPathFactory, trained_dir):
    root = tmp_path_factory.mktemp("fuzz-models")  # a copy: the fuzzer writes grasps
    shutil.copytree(trained_dir / "blob", root / "blob")
    shutil.copytree(root / "blob", root / "blob-b")  # a second model, for listing
    app = create_app(root, fit_timeout_s=20, queue_timeout_s=20, max_body_bytes=2 * 1024 * 1024)
    with TestClient(app):  # runs the lifespan (and stops the fit workers after the module)
        yield app


@pytest.fixture(scope="module")
def api_schema(fuzz_app):
    return schemathesis.openapi.from_asgi("/openapi.json", fuzz_app)


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.parametrize()
@settings(
    max_examples=int(os.environ.get("SHAPESPACE_FUZZ_EXAMPLES", "12")),  # more on demand
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=True,
)
def test_api_conforms_to_its_schema(case) -> None:
    # positive_data_acceptance is left out: a schema-valid request can still be unusable
    # (a latent of the wrong length for this model, 5 points), which is a documented 422
    response = case.call_and_validate(excluded_checks=[positive_data_acceptance])
    assert response.status_code < 500, response.text


def test_the_schema_documents_the_error_body(api_schema) -> None:
    raw = api_schema.raw_schema
    assert "ErrorBody" in raw["components"]["schemas"]
    op = raw["paths"]["/models/{name}/complete"]["post"]
    assert set(op["requestBody"]["content"]) == {
        "multipart/form-data",
        "application/octet-stream",
        "application/json",
    }
    for code in ("404", "413", "415", "422", "503", "504"):
        ref = op["responses"][code]["content"]["application/json"]["schema"]["$ref"]
        assert ref.endswith("/ErrorBody")
    assert Path(__file__).exists()
