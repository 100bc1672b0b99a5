"""Operations: /metrics (Prometheus text, parsed back), /readyz, X-Request-ID in and out and
carried into the job's JSON log lines."""

from __future__ import annotations

import json
import logging

import pytest
from dramatiq.brokers.stub import StubBroker
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from service_backends import service_client
from sqlalchemy import select
from test_service_flows import FLOOR_ROI, _upload, box_data  # noqa: F401 (a fixture)

from slcapture.service import Settings, create_app
from slcapture.service.broker import DramatiqQueue, serve_broker
from slcapture.service.db import Database, JobRow
from slcapture.service.devices import DeviceManager
from slcapture.service.jobs import JobKind
from slcapture.service.observe import REQUEST_ID, JsonFormatter


def _samples(text: str) -> dict:
    """``{(sample name, frozenset(labels)): value}`` of a Prometheus text page."""
    out = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[(s.name, frozenset(s.labels.items()))] = s.value
    return out


def _value(samples, name, **labels):
    return samples.get((name, frozenset(labels.items())))


def test_metrics_count_requests_jobs_and_measurement_outcomes(tmp_path, box_data,  # noqa: F811
                                                             backend):
    with service_client(tmp_path, backend) as c:
        rec_id, cal_id = _upload(c, box_data)
        for _ in range(3):
            assert c.get("/v1/health").status_code == 200
        assert c.get("/v1/no-such-route").status_code == 404
        body = {"recording_id": rec_id, "frame": 0, "calibration_id": cal_id}
        assert c.post("/v1/dimensioning", json=body).status_code == 200
        assert c.post("/v1/dimensioning", json={**body, "roi": list(FLOOR_ROI)}).status_code == 422
        services = c.app.state.services
        if backend == "embedded":  # a job run by hand: the worker thread is this process's
            services.jobs.stop()
            services.jobs.kinds["echo"] = JobKind(lambda ctx: {"ok": True})
            services.jobs.submit("echo", {})
            queued = _samples(c.get("/metrics").text)
            assert _value(queued, "slcapture_jobs", state="queued") == 1
            services.jobs.run_one()
        r = c.get("/metrics")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
        m = _samples(r.text)
    req = "slcapture_http_request_duration_seconds_count"
    assert _value(m, req, method="GET", route="/v1/health", status="200") == 3
    assert _value(m, req, method="GET", route="<unmatched>", status="404") == 1
    assert _value(m, req, method="POST", route="/v1/dimensioning", status="200") == 1
    assert _value(m, req, method="POST", route="/v1/dimensioning", status="422") == 1
    assert _value(m, "slcapture_measurements_total", outcome="stored") == 1
    assert _value(m, "slcapture_measurements_total", outcome="no_box") == 1
    assert _value(m, "slcapture_jobs", state="queued") == 0
    if backend == "embedded":
        assert _value(m, "slcapture_job_duration_seconds_count", kind="echo",
                      state="done") == 1
    else:  # the jobs ran on the worker (its --metrics-port); here: the broker's queue
        assert _value(m, "slcapture_broker_messages") == 0
        assert _value(m, "slcapture_jobs", state="running") == 0


def test_readyz_names_what_is_unreachable(tmp_path, monkeypatch, backend):
    with service_client(tmp_path, backend) as c:
        r = c.get("/readyz")
        assert r.status_code == 200
        assert r.json() == {"status": "ready", "checks": {
            "database": "ok", "data_store": "ok",
            **({"broker": "ok"} if backend == "redis-pg" else {})}}

        def full(*_):
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(c.app.state.services.data, "ping", full)
        r = c.get("/readyz")
        assert r.status_code == 503
        err = r.json()["error"]
        assert err["code"] == "not_ready" and "data_store" in err["message"]
        assert err["details"]["database"] == "ok"
        assert "No space left" in err["details"]["data_store"]
    # a broker nobody listens on: the broker check fails, the others pass
    s = Settings(data_dir=tmp_path / "b", open_devices=False, broker="redis://127.0.0.1:1/0")
    with TestClient(create_app(s, devices=DeviceManager([]))) as c:
        r = c.get("/readyz")
        assert r.status_code == 503
        details = r.json()["error"]["details"]
        assert details["database"] == "ok" and details["data_store"] == "ok"
        assert "ConnectionError" in details["broker"]


def test_request_id_in_and_out_and_into_the_job(tmp_path, box_data):  # noqa: F811
    with service_client(tmp_path, "stub") as c:
        assert c.get("/v1/health", headers={"X-Request-ID": "req-42.a"}).headers[
            "x-request-id"] == "req-42.a"
        made = c.get("/v1/health").headers["x-request-id"]
        assert len(made) == 32 and int(made, 16) >= 0
        bad = c.get("/v1/health", headers={"X-Request-ID": "no spaces <allowed>"})
        assert bad.headers["x-request-id"] != "no spaces <allowed>"
        assert c.get("/v1/nope", headers={"X-Request-ID": "e-1"}).headers["x-request-id"] == "e-1"
        rec_id, cal_id = _upload(c, box_data)
        r = c.post("/v1/dimensioning", headers={"X-Request-ID": "measure-7"},
                   json={"recording_id": rec_id, "frame": 0, "calibration_id": cal_id})
        assert r.status_code == 200 and r.headers["x-request-id"] == "measure-7"
        row = c.app.state.services.db.scalars(select(JobRow).where(JobRow.kind == "dimension"))[0]
        assert row.params["_request_id"] == "measure-7"


def test_job_log_lines_carry_request_and_job_ids(tmp_path):
    """A worker's JSON log lines of a job name the submitting request's id and the job's."""
    records = []

    class Keep(logging.Handler):
        def emit(self, record):
            records.append(self.format(record))

    handler = Keep()
    handler.setFormatter(JsonFormatter())
    job_log = logging.getLogger("slcapture.test.job")
    job_log.addHandler(handler)
    job_log.setLevel(logging.INFO)
    broker = StubBroker()
    db = Database(f"sqlite:///{tmp_path / 'q.db'}")
    db.create_all()

    def loud(ctx):
        job_log.info("measuring %s", ctx.params["what"])
        return {}

    kinds = {"loud": JobKind(loud)}
    api, work = DramatiqQueue(db, kinds, broker), DramatiqQueue(db, kinds, broker)
    worker = serve_broker(work)
    try:
        token = REQUEST_ID.set("req-from-station-3")
        try:
            job = api.submit("loud", {"what": "a box"})
        finally:
            REQUEST_ID.reset(token)
        assert api.wait(job.id, 20).state == "done"
    finally:
        worker.stop()
        work.unserve()
        job_log.removeHandler(handler)
        db.dispose()
    lines = [json.loads(r) for r in records]
    assert lines == [{"ts": lines[0]["ts"], "level": "info", "logger": "slcapture.test.job",
                      "message": "measuring a box", "request_id": "req-from-station-3",
                      "job_id": job.id}]


def test_log_format_is_checked():
    from slcapture.service.observe import configure_logging

    with pytest.raises(ValueError, match="'text' or 'json'"):
        configure_logging("xml")
