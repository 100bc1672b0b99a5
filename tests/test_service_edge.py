"""Edge nodes and the CPU-heavy work on the queue.

An edge node (``slcapture serve --edge``) owns the cameras of its machine: it captures,
stages the frames in the shared data store and queues the work; a worker with no devices
computes and stores in the shared database. Run on the real message path: Dramatiq's
``StubBroker`` (``stub``) and Redis + PostgreSQL with a ``slcapture worker`` process
(``redis-pg``, marked integration). Refinements, station tares and verifications are queue
jobs there too, stored once when a job is delivered again.
"""

from __future__ import annotations

import numpy as np
import pytest
from service_backends import REDIS_PG, service_client
from sqlalchemy import select, update
from test_service_flows import BOX_TRUTH_SIZE_M, FLOOR_ROI, _upload, box_data  # noqa: F401

from drivers.replay import ReplayCamera
from drivers.storage import load_recording
from slcapture.service.db import JobRow, RefinementRow, VerificationRow
from slcapture.service.devices import DeviceManager

EDGE_BACKENDS = ["stub", REDIS_PG]


def _edge(tmp_path, backend, devices):
    """An edge node on ``backend``: ``edge`` on, a database shared with the workers."""
    extra = {"database": f"sqlite:///{tmp_path / 'shared.db'}"} if backend == "stub" else {}
    return service_client(tmp_path, backend, devices, edge=True, **extra)


@pytest.mark.parametrize("backend", EDGE_BACKENDS)
def test_edge_node_captures_and_workers_measure(tmp_path, box_data, backend):  # noqa: F811
    cam = ReplayCamera(f"replay://{box_data['rec']}?loop=1", box_data["rec"], loop=True)
    devices = DeviceManager.from_cameras({"dev0": cam}, rate_hz=20)
    serial = load_recording(box_data["rec"]).device["serial"]
    with _edge(tmp_path, backend, devices) as c:
        services = c.app.state.services
        assert services.settings.edge and services.jobs.remote
        assert services.leader is None  # job recovery is the replicas' (the lease)
        _, cal_id = _upload(c, box_data)
        assert c.put("/v1/devices/dev0/calibration",
                     json={"calibration_id": cal_id}).status_code == 200
        assert c.put("/v1/stations/st1", json={"device_id": "dev0"}).status_code == 201
        t = c.post("/v1/stations/st1/tare", json={"roi": list(FLOOR_ROI)})
        assert t.status_code == 200, t.text
        assert abs(t.json()["floor"]["distance_m"] - 0.85) < 0.02  # the scene's floor
        r = c.post("/v1/dimensioning", json={"station_id": "st1"},
                   headers={"Idempotency-Key": "e-1"})
        assert r.status_code == 200, r.text
        m = r.json()
        assert np.abs(np.array(m["size_m"]) - BOX_TRUTH_SIZE_M).sum() < 0.03
        assert m["floor_check"]["moved"] is False  # the worker saw the edge's tare
        # the worker has no devices: the capturing device's identity came with the job
        assert m["provenance"]["device"] | {"vendor": None, "model": None} == {
            "id": "dev0", "serial": serial, "vendor": None, "model": None}
        kept = c.get(f"/v1/recordings/{m['provenance']['recording_id']}").json()
        assert kept["source"] == "measurement" and kept["device_id"] == "dev0"
        jobs = {row.kind: row for row in services.db.scalars(select(JobRow))}
        assert set(jobs) == {"tare", "dimension"}
        assert all(j.state == "done" and j.progress == 1.0 for j in jobs.values())
        staged = jobs["dimension"].params["frame"]["staged"]
        assert len(staged) == 1  # the captured frame went through the data store …
        assert not services.data.local("frames", staged[0]).exists()  # … and was dropped
        assert c.post("/v1/dimensioning", json={"station_id": "st1"},
                      headers={"Idempotency-Key": "e-1"}).json()["id"] == m["id"]
    devices.close()


def test_edge_needs_broker_database_and_devices(tmp_path, capsys):
    from pydantic import ValidationError

    from slcapture.cli import main
    from slcapture.service import Settings
    from slcapture.service.app import Services, StartupError

    assert main(["serve", "--edge"]) == 2
    assert "--edge needs --device URI" in capsys.readouterr().err
    assert main(["serve", "--edge", "--device", "sim://astra"]) == 2
    assert "--edge needs --broker redis://" in capsys.readouterr().err
    assert main(["serve", "--edge", "--device", "sim://astra",
                 "--broker", "redis://127.0.0.1:1/0"]) == 2
    err = capsys.readouterr().err
    assert "an edge node needs database" in err and "--database" in err
    with pytest.raises(ValidationError, match="an edge node needs database"):
        Settings(edge=True)
    with pytest.raises(StartupError, match="an edge node needs a broker"):
        Services(Settings(edge=True, database="sqlite://", data_dir=tmp_path))


def _redeliver(services, job_id: str) -> None:
    """The job delivered again after it finished (a worker killed between storing and
    acknowledging): back to queued, its message sent again."""
    with services.db.session() as s:
        s.execute(update(JobRow).where(JobRow.id == job_id).values(state="queued"))
    services.jobs._dispatch(services.jobs.get(job_id))
    services.jobs.wait(job_id, 60)


@pytest.mark.parametrize("backend", ["stub", REDIS_PG])
def test_refinement_tare_verify_are_jobs_stored_once(tmp_path, box_data, backend):  # noqa: F811
    with service_client(tmp_path, backend) as c:
        services = c.app.state.services
        rec_id, cal_id = _upload(c, box_data)
        r = c.post("/v1/refinements", json={"recording_id": rec_id, "frame": 0,
                                            "calibration_id": cal_id, "primitive": "plane",
                                            "roi": list(FLOOR_ROI)})
        assert r.status_code == 200, r.text
        ref = r.json()
        assert c.get(f"/v1/refinements/{ref['id']}").json() == ref
        assert c.put("/v1/stations/st1", json={}).status_code == 201
        t = c.post("/v1/stations/st1/tare", json={"recording_id": rec_id, "roi": list(FLOOR_ROI)})
        assert t.status_code == 200, t.text
        v = c.post("/v1/stations/st1/verify", json={"reference_m": BOX_TRUTH_SIZE_M.tolist(),
                                                   "recording_id": rec_id,
                                                   "calibration_id": cal_id})
        assert v.status_code == 200, v.text
        assert v.json()["n"] == 2 and v.json()["refused"] == 0
        jobs = {row.kind: row for row in services.db.scalars(select(JobRow))}
        assert set(jobs) == {"refine", "tare", "verify"}
        assert all(j.state == "done" and j.progress == 1.0 for j in jobs.values())
        # the ids come from the jobs': a job delivered again answers with what it stored
        assert ref["id"].split("_", 1)[1] == jobs["refine"].id.split("_", 1)[1]
        for kind in ("refine", "verify"):
            _redeliver(services, jobs[kind].id)
            again = services.jobs.get(jobs[kind].id)
            assert again.state == "done" and again.attempts == 2
        assert services.jobs.get(jobs["refine"].id).result["id"] == ref["id"]
        assert services.jobs.get(jobs["verify"].id).result["id"] == v.json()["id"]
        assert len(services.db.scalars(select(RefinementRow))) == 1
        assert len(services.db.scalars(select(VerificationRow))) == 1
        # a refusal of the worker is the same 422 as in-process
        bad = c.post("/v1/refinements", json={"recording_id": rec_id, "frame": 0,
                                              "calibration_id": cal_id, "primitive": "plane",
                                              "init": {"normal": [0, 0, 1],
                                                       "distance_m": 0.001}})
        assert bad.status_code == 422 and bad.json()["error"]["code"] == "refinement_failed"
        from slcapture.service import measure

        with pytest.raises(ValueError, match="a refinement on a broker queue needs its job_"):
            measure.refinement(services, frame=services.caches.frame(rec_id, 0),
                               calibration=services.caches.calibration(cal_id), kind="plane",
                               init=None, mask=None, roi=None, method="fast")
