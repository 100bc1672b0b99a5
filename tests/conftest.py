"""Shared test fixtures.

``simulate(scene, frames=1, seed=0)`` renders frames of a scene in
``fixtures/scenes/`` with the simulator and returns ``(frames, calibration,
simulator)``; results are cached for the whole test session so that several
test modules can use the same rendered frames without paying for them twice.
"""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
FIXTURES = REPO / "fixtures"
SCENES = FIXTURES / "scenes"


@pytest.fixture
def simulate_wall_with(tmp_path, capsys):
    """``simulate_wall_with(**unit)``: ``slcapture simulate`` of ``white_wall_1.2m`` with
    these ``unit`` fields added (one frame, ``--export-calibration``); returns
    ``(recording dir, calibration dir)``."""
    import json

    from slcapture.cli import main

    def _run(**unit):
        doc = json.loads((SCENES / "white_wall_1.2m.json").read_text())
        doc["unit"].update(unit)
        path = tmp_path / "wall.json"
        path.write_text(json.dumps(doc))
        rec, cal_dir = tmp_path / "rec", tmp_path / "cal"
        assert main(["simulate", str(path), "--out", str(rec), "--frames", "1",
                     "--export-calibration", str(cal_dir)]) == 0
        capsys.readouterr()
        return rec, cal_dir

    return _run


@pytest.fixture(autouse=True, scope="session")
def _testclient_host():
    """Starlette's TestClient sends ``Host: testserver``: let the service answer to it (it
    answers only to loopback names and its listen address by default). Session-wide, so that
    module-scoped apps see it too."""
    import os

    old = os.environ.get("SLCAPTURE_ALLOWED_HOSTS")
    os.environ["SLCAPTURE_ALLOWED_HOSTS"] = '["testserver"]'
    yield
    if old is None:
        del os.environ["SLCAPTURE_ALLOWED_HOSTS"]
    else:
        os.environ["SLCAPTURE_ALLOWED_HOSTS"] = old


@pytest.fixture(autouse=True, scope="session")
def _redis_pg_cluster(tmp_path_factory):
    """The ``redis-pg`` backend's shared database, data directory and worker
    (``service_backends.RedisPgCluster``): started by the first test that needs it, stopped
    (and its database dropped) at the end of the session."""
    import service_backends

    service_backends.CLUSTER_ROOT[:] = [lambda: tmp_path_factory.mktemp("redis-pg")]
    yield
    service_backends.close_cluster()


def _names(argnames) -> list[str]:
    if isinstance(argnames, str):
        return [n.strip() for n in argnames.split(",")]
    return list(argnames)


def pytest_generate_tests(metafunc):
    """A test taking ``backend`` runs once on each of ``service_backends.API_BACKENDS``
    (embedded, and redis-pg marked ``integration``) and opens the service with
    ``service_client(tmp_path, backend, …)``; a test's own parametrize of ``backend`` (e.g.
    ``BACKENDS``, with stub) wins."""
    if "backend" in metafunc.fixturenames and not any(
            m.name == "parametrize" and "backend" in _names(m.args[0])
            for m in metafunc.definition.iter_markers()):
        from service_backends import API_BACKENDS

        metafunc.parametrize("backend", API_BACKENDS)


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    return FIXTURES


@pytest.fixture(scope="session")
def simulate():
    from drivers.sim import Simulator, load_scene

    cache: dict[tuple[str, int, int], tuple] = {}

    def _simulate(scene: str, frames: int = 1, seed: int = 0):
        key = (scene, frames, seed)
        if key not in cache:
            path = Path(scene)
            if not path.is_absolute() and not path.exists():
                path = SCENES / (scene if scene.endswith(".json") else scene + ".json")
            sim = Simulator(load_scene(path), seed=seed)
            rendered = [sim.render(i) for i in range(frames)]
            cache[key] = (rendered, sim.true_calibration(), sim)
        return cache[key]

    return _simulate


#: the modules that take longest (CPU seconds on 2 busy cores, ``pytest --durations``): they
#: start first, so that no worker is left with one of them while the other idles at the end
HEAVY_FIRST = ("test_trust", "test_service_http", "test_service_sigma", "test_verify",
               "test_uncertainty", "test_service_solve", "test_sim_effects", "test_calib_sim",
               "test_detect_station", "test_demo", "test_sim_device", "test_service_ops")


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (``make test`` runs ``-n auto --dist loadgroup``) every test marked
    ``integration`` runs on one worker: they share one PostgreSQL server, one Redis db and
    the session's ``slcapture worker`` (``service_backends.RedisPgCluster``), which a second
    worker would empty under them. The other tests of a module run on one worker too (their
    module-scoped fixtures — rendered frames, recordings — are then made once), the modules
    of ``HEAVY_FIRST`` first."""
    for item in items:
        if item.get_closest_marker("integration") is not None:
            item.add_marker(pytest.mark.xdist_group("servers"))
        else:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda it: rank.get(it.module.__name__.rsplit(".", 1)[-1], len(rank)))


def pytest_sessionfinish(session, exitstatus):
    """An xdist worker hands its conformance record to the controller (``workeroutput``)."""
    exercised = getattr(session.config, "_slcapture_backends", None)
    if exercised and hasattr(session.config, "workeroutput"):
        session.config.workeroutput["slcapture_backends"] = dict(exercised)


def pytest_configure(config):
    import os

    if os.environ.get("PYTEST_XDIST_WORKER"):  # one of several workers: one OpenCV thread
        import cv2

        cv2.setNumThreads(1)
    if config.pluginmanager.hasplugin("xdist"):
        config.pluginmanager.register(_XdistBackends(config), "slcapture-xdist-backends")


class _XdistBackends:
    """Merges the workers' conformance records into the controller's (its summary)."""

    def __init__(self, config) -> None:
        self.config = config

    def pytest_testnodedown(self, node, error):
        got = getattr(node, "workeroutput", {}).get("slcapture_backends") or {}
        store = getattr(self.config, "_slcapture_backends", None)
        if store is None:
            store = self.config._slcapture_backends = {}
        for name, state in got.items():
            if not store.get(name, "").startswith("exercised"):
                store[name] = state


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """Print which device backends the conformance suite exercised (tests/test_conformance.py)."""
    exercised = getattr(config, "_slcapture_backends", None)
    if exercised:
        terminalreporter.write_sep("-", "device backends exercised by the conformance suite")
        for name, state in sorted(exercised.items()):
            terminalreporter.write_line(f"{name:<20} {state}")
