"""The Viser scene's pure parts (flag routes, ground clicks) and port handling at start-up."""

from __future__ import annotations

import socket
import subprocess
import sys

import numpy as np
import pytest

from server.__main__ import bind
from server.scene import Route, ViserScene, ground_hit
from server.schemas import Limits
from tests.live_server import loopback_settings

STANDING = np.array([[0.0, 0.0, z] for z in np.linspace(0.1, 1.6, 13)])  # a column of links


def test_ground_hit_meets_z0_and_skips_the_sky_and_the_character() -> None:
    hit = ground_hit(np.array([4.0, 0.0, 2.0]), np.array([-1.0, 0.5, -1.0]), STANDING)
    np.testing.assert_allclose(hit, [2.0, 1.0])
    assert ground_hit(np.array([4.0, 0.0, 2.0]), np.array([-1.0, 0.0, 0.2]), STANDING) is None
    # Aimed at the chest: the character is in the way.
    at_chest = np.array([0.0, 0.0, 1.2]) - np.array([4.0, 0.0, 2.0])
    assert ground_hit(np.array([4.0, 0.0, 2.0]), at_chest, STANDING) is None


def test_route_maps_session_flags_to_the_numbered_flags() -> None:
    route = Route()
    assert [p.tolist() for p in route.add(np.array([1.0, 0.0]))] == [[1.0, 0.0]]
    route.route_applied()
    assert route.shown_index(0) == 0
    route.reached[0] = True
    # Flag 2 is sent alone (flag 1 was reached), so the session's flag 0 is flag 2.
    assert [p.tolist() for p in route.add(np.array([2.0, 0.0]))] == [[2.0, 0.0]]
    assert route.shown_index(0) == 0  # until the session applies the new route
    route.route_applied()
    assert route.shown_index(0) == 1
    route.clear()
    assert route.shown_index(0) is None  # events of the old route are ignored
    route.route_applied()
    route.add(np.array([0.0, 3.0]))
    route.route_applied()
    assert route.shown_index(0) == 0 and route.shown_index(1) is None


def _listening_port() -> socket.socket:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    return sock


def test_taken_ports_fail_loudly() -> None:
    with _listening_port() as taken:
        port = taken.getsockname()[1]
        with pytest.raises(SystemExit, match=f"API port {port} on 127.0.0.1 is in use"):
            bind("127.0.0.1", port, "API")
        settings = loopback_settings(viser=True, viser_port=port)
        with pytest.raises(OSError, match=f"Viser port {port} .* in use"):
            ViserScene.start(settings, sessions=None, limits=Limits.from_settings(settings))


def test_server_command_exits_non_zero_when_its_port_is_taken() -> None:
    with _listening_port() as taken:
        port = taken.getsockname()[1]
        done = subprocess.run([sys.executable, "-m", "server", "--api-port", str(port)],
                              capture_output=True, text=True, timeout=120)
    assert done.returncode != 0
    assert f"API port {port} on 127.0.0.1 is in use" in done.stderr
