"""MAVSDK (an independent MAVLink implementation) flies the stub as it would an aircraft."""

from __future__ import annotations

import pytest
from support import wait_until

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action, ActionError  # noqa: E402
from mavsdk.plugins.telemetry import Telemetry  # noqa: E402

pytestmark = pytest.mark.integration


def test_mavsdk_discovers_vehicles_and_arms(swarm_factory) -> None:
    n = 3
    h = swarm_factory(n)
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        for v in h.swarm.vehicles:
            # MAVSDK >= 2 spells a TCP client connection tcpout://host:port.
            sdk.add_any_connection(f"tcpout://127.0.0.1:{v.port}")
        wait_until(lambda: len(sdk.get_systems()) == n, 10, "MAVSDK to discover every vehicle")
        systems = sdk.get_systems()
        assert sorted(s.get_system_id() for s in systems) == list(range(1, n + 1))
        for s in systems:
            assert s.has_autopilot()
            # A system can be discovered from another message before its heartbeat has told
            # MAVSDK which autopilot it runs (seen on a loaded machine): wait for that heartbeat.
            wait_until(lambda s=s: int(s.autopilot_type()) == 2, 10, "MAVSDK to see an ArduPilot heartbeat")
        s = next(s for s in systems if s.get_system_id() == 2)
        tel, act = Telemetry(s), Action(s)
        home = h.call(lambda: h.swarm.vehicle(2).ap.truth())

        def position_ok():
            p = tel.position()
            return p if abs(p.latitude_deg - home[0]) < 1e-4 else None

        p = wait_until(position_ok, 10, "a valid position")
        assert p.longitude_deg == pytest.approx(home[1], abs=1e-4)
        assert p.absolute_altitude_m == pytest.approx(home[2], abs=1.0)
        assert tel.flight_mode().name == "MANUAL"

        def arm():
            try:
                act.arm()
                return True
            except ActionError:
                return False  # pre-arm not passed yet: ArduPilot answers FAILED

        wait_until(arm, 10, "arming", poll=0.2)
        wait_until(tel.armed, 5, "armed in telemetry")
        assert h.call(lambda: h.swarm.vehicle(2).ap.armed)
        assert not h.call(lambda: h.swarm.vehicle(1).ap.armed)
    finally:
        sdk.destroy()
