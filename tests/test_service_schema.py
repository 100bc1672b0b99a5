"""Schemathesis over /openapi.json: generated requests to every operation, no server error,
every answer matches its documented response schema, and every error answer carries a code
of the documented list (``ERROR_CODES``).

Bounded: a few examples per operation (``SLCAPTURE_SCHEMA_EXAMPLES``, default 8) so that the
run stays within seconds; a fake camera stands in for the device.
"""

from __future__ import annotations

import os

import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from test_service_helpers import FakeCamera

from slcapture.service import Settings, create_app
from slcapture.service.devices import DeviceManager
from slcapture.service.errors import ERROR_CODES

schemathesis = pytest.importorskip("schemathesis")
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import response_schema_conformance  # noqa: E402

EXAMPLES = int(os.environ.get("SLCAPTURE_SCHEMA_EXAMPLES", "8"))


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    devices = DeviceManager.from_cameras({"dev0": FakeCamera()})
    settings_ = Settings(data_dir=tmp_path_factory.mktemp("schema") / "data", open_devices=False,
                         frame_timeout_s=1.0)
    app = create_app(settings_, devices=devices)
    with TestClient(app):  # runs the lifespan: app.state.services stays set for the run
        schema = schemathesis.openapi.from_asgi("/openapi.json", app)
        yield {op.label: op for op in (r.ok() for r in schema.get_all_operations())}
    devices.close()


def test_every_operation_is_covered(api):
    assert {"POST /v1/dimensioning", "POST /v1/recordings", "GET /v1/jobs/{job_id}",
            "POST /v1/calibration-sessions/{sid}/shots"} <= set(api)


def test_no_server_errors(api):
    failures = []
    for label, operation in sorted(api.items()):

        @given(case=operation.as_strategy())
        @settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
                  suppress_health_check=list(HealthCheck), database=None)
        def run(case):
            if case.path.endswith("preview.mjpg"):
                case.query = {**(case.query or {}), "frames": 1}  # a stream must end
            response = case.call()
            # answers match their documented schemas (errors too: ErrorBody)
            case.validate_response(response, checks=[not_a_server_error,
                                                     response_schema_conformance])
            if response.status_code >= 400:  # every error answer carries a documented code
                code = response.json()["error"]["code"]
                assert code in ERROR_CODES, f"undocumented code {code!r}: {response.text}"
                assert ERROR_CODES[code][0] == response.status_code or code in (
                    "invalid_request", "not_found"), response.text

        try:
            run()
        except Exception as exc:  # collect every operation's failure, then report them all
            failures.append(f"{label}: {type(exc).__name__}: {str(exc)[:800]}")
    assert not failures, "\n\n".join(failures)
