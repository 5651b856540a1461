"""The Viser humanoid drawer on a real (loopback, browserless) Viser server."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import viser
from PIL import Image

from core.character.kinematics import collider_z_extent, forward_kinematics
from core.character.skeleton import SKELETON, Geom
from core.viz.humanoid import (
    GHOST_COLOR,
    GHOST_OPACITY,
    GHOST_PREFIX,
    GROUND_NODE,
    HUMANOID_PREFIX,
    HumanoidDrawer,
    geom_mesh,
    link_color,
    link_mesh,
    link_node_name,
    setup_stage,
)
from core.viz.play_clip import start_server
from core.viz.render_character import check_not_blank, free_loopback_port, standing_pose

TOL = 1e-5  # [m] mesh vertices travel as float32


@pytest.fixture(scope="module")
def server() -> Iterator[viser.ViserServer]:
    port = free_loopback_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    assert server.get_port() == port
    yield server
    server.stop()
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", port))  # fails if the server still held its port


def random_pose(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Link frames (13, 3), (13, 4) of a random but valid q."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1.0, 1.0, SKELETON.q_size)
    q[3:7] /= np.linalg.norm(q[3:7])
    return forward_kinematics(q)


def test_one_node_per_link(server: viser.ViserServer) -> None:
    drawer = HumanoidDrawer(server, prefix="/test_nodes")
    expected = tuple(f"/test_nodes/{name}" for name in SKELETON.names)
    assert drawer.node_names == expected
    assert expected == tuple(link_node_name("/test_nodes", n) for n in SKELETON.names)
    assert len(drawer.handles) == SKELETON.num_links == 13
    drawer.remove()


def test_update_moves_every_link(server: viser.ViserServer) -> None:
    drawer = HumanoidDrawer(server, prefix="/test_update")
    for seed in (0, 1):  # twice, so the second update really moves already-placed nodes
        pos, rot = random_pose(seed)
        drawer.update(pos, rot)
        np.testing.assert_allclose([h.position for h in drawer.handles], pos, atol=1e-12)
        np.testing.assert_allclose([h.wxyz for h in drawer.handles], rot, atol=1e-12)
    with pytest.raises(ValueError, match="expected link_pos"):
        drawer.update(pos[:-1], rot)
    drawer.remove()


@pytest.mark.parametrize("geom", [g for link in SKELETON.links for g in link.geoms],
                         ids=lambda g: g.kind)
def test_geom_mesh_matches_shape(geom: Geom) -> None:
    mesh = geom_mesh(geom)
    if geom.kind == "sphere":
        half_extent = np.full(3, geom.size[0])
    elif geom.kind == "capsule":
        radius, half_length = geom.size
        half_extent = np.array([radius, radius, half_length + radius])
    else:
        half_extent = np.array(geom.size)
    np.testing.assert_allclose(mesh.bounds, [geom.pos - half_extent, geom.pos + half_extent],
                               atol=TOL)


def test_capsule_extent_is_length_plus_caps() -> None:
    thigh = SKELETON.links[SKELETON.index("right_thigh")]
    radius, half_length = thigh.geoms[0].size
    extent = geom_mesh(thigh.geoms[0]).extents
    assert extent[2] == pytest.approx(2 * (half_length + radius), abs=TOL)
    assert extent[:2] == pytest.approx([2 * radius, 2 * radius], abs=TOL)


def test_node_meshes_hold_every_shape_of_their_link(server: viser.ViserServer) -> None:
    drawer = HumanoidDrawer(server, prefix="/test_meshes")
    for link, handle in zip(SKELETON.links, drawer.handles, strict=True):
        vertices = np.asarray(handle.vertices)
        bounds = np.stack([vertices.min(axis=0), vertices.max(axis=0)])
        np.testing.assert_allclose(bounds, link_mesh(link).bounds, atol=TOL)
        assert handle.color == link_color(link.name)
        assert handle.opacity is None and handle.cast_shadow
    # The forearm node carries the hand too: it reaches one hand radius past the sphere.
    forearm = SKELETON.links[SKELETON.index("left_forearm")]
    hand = forearm.geoms[1]
    lowest = np.asarray(drawer.handles[SKELETON.index("left_forearm")].vertices)[:, 2].min()
    assert lowest == pytest.approx(hand.pos[2] - hand.size[0], abs=TOL)
    drawer.remove()


def test_ghost_coexists_with_character(server: viser.ViserServer) -> None:
    character = HumanoidDrawer(server)
    ghost = HumanoidDrawer(server, prefix=GHOST_PREFIX, color=GHOST_COLOR, opacity=GHOST_OPACITY)
    assert not set(character.node_names) & set(ghost.node_names)
    assert all(n.startswith(HUMANOID_PREFIX + "/") for n in character.node_names)
    for handle in ghost.handles:
        assert handle.color == GHOST_COLOR
        assert handle.opacity == pytest.approx(GHOST_OPACITY)
        assert not handle.cast_shadow and not handle.receive_shadow
    ghost.visible = False
    assert not ghost.visible and character.visible
    ghost.remove()
    character.remove()


def test_stage_floor_node(server: viser.ViserServer) -> None:
    assert setup_stage(server).name == GROUND_NODE


def test_standing_pose_is_on_the_floor() -> None:
    low, high = collider_z_extent(*standing_pose())
    assert low.min() == pytest.approx(0.0, abs=1e-9)
    assert high.max() == pytest.approx(1.62, abs=0.01)  # the character's height [m]


def test_start_server_refuses_a_taken_port() -> None:
    port = free_loopback_port()
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as blocker:
        blocker.bind(("127.0.0.1", port))
        blocker.listen()
        with pytest.raises(SystemExit, match=f"port {port}"):
            start_server("127.0.0.1", port)


def test_blank_images_are_rejected(tmp_path: Path) -> None:
    blank = tmp_path / "blank.png"
    Image.new("RGB", (64, 48), (255, 255, 255)).save(blank)
    with pytest.raises(RuntimeError, match="blank"):
        check_not_blank(blank)
    busy = tmp_path / "busy.png"
    pixels = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(busy)
    assert check_not_blank(busy) > 50
