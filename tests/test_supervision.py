"""``goalvlm run``'s supervisor with real processes on 127.0.0.1: a model server or the broker that dies is
restarted (up to a limit) instead of ending the run; losing the simulator ends it with the reason."""

from __future__ import annotations

import io
import signal

import pytest
from goalvlm.launcher import LocalStation, Supervisor, free_port

pytestmark = pytest.mark.timeout(240)


def test_a_killed_model_server_or_broker_is_restarted_and_a_killed_simulator_ends_the_run(tmp_path):
    station = LocalStation(f"sup{free_port()}", tmp_path / "logs", {})
    out = io.StringIO()
    try:
        services = [station.start("detector"), station.start("fusion"), station.start("sim")]
        for svc in services:
            station.wait_ready(svc, 180)
        supervisor = Supervisor(station, max_restarts=1, stream=out)
        assert supervisor.check() is None  # all alive: nothing to do
        for name in ("detector", "fusion"):
            first = station.services[name].popen.pid
            station.kill(name, signal.SIGKILL)
            assert supervisor.check() is None
            restarted = station.services[name]
            assert restarted.popen.pid != first
            station.wait_ready(restarted, 180)  # serving again
        assert "detector exited (-9): restarting (1/1)" in out.getvalue()
        station.kill("detector", signal.SIGKILL)  # past the limit: the run cannot go on
        assert "detector died 2 times" in supervisor.check()
        station.restart("detector")
        station.kill("sim", signal.SIGKILL)
        reason = supervisor.check()
        assert reason is not None and reason.startswith("sim died")
    finally:
        station.close()
