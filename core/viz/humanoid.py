"""Drawing the humanoid (and its stage: floor and lights) in a Viser scene.

Every Viser picture of the character goes through `HumanoidDrawer`: one mesh node per link,
built from the link's collision shapes in `SKELETON` (so what you see is what MuJoCo
collides), posed each frame with the link world frames from forward kinematics. Several
characters coexist under different name prefixes, e.g. the simulated character opaque and a
translucent "ghost" of the planned motion.

Node names (the scene tree) are defined here and nowhere else.
"""

from __future__ import annotations

import numpy as np
import trimesh
import viser

from core.character.skeleton import SKELETON, Geom, Link, Skeleton

HUMANOID_PREFIX = "/humanoid"  # the main (simulated or played-back) character
GHOST_PREFIX = "/ghost"  # a translucent preview of a plan
GROUND_NODE = "/ground"
FILL_LIGHT_NODE = "/lights/fill"

Rgb = tuple[int, int, int]  # sRGB, 0-255 per channel

# A soft mannequin palette; the character's right side is warm and its left side cool, so
# the gait reads at a glance (the character's left is +y).
TORSO_COLOR: Rgb = (98, 116, 170)
HEAD_COLOR: Rgb = (236, 210, 178)
RIGHT_COLOR: Rgb = (226, 132, 94)
LEFT_COLOR: Rgb = (96, 168, 190)
GHOST_COLOR: Rgb = (150, 190, 255)  # with GHOST_OPACITY, for a plan preview
GHOST_OPACITY = 0.35

FLOOR_COLOR: Rgb = (236, 236, 230)
GRID_CELL_COLOR: Rgb = (205, 205, 198)
GRID_SECTION_COLOR: Rgb = (160, 160, 152)
FLOOR_FADE_DISTANCE = 25.0  # [m] from the camera
SKY_LIGHT_COLOR: Rgb = (255, 255, 255)
GROUND_LIGHT_COLOR: Rgb = (160, 150, 140)  # light bounced off the warm grey floor

# Tessellation: fine enough to look round at full-screen size, small enough that all 13
# meshes (about 8k vertices) reach a new browser tab instantly.
_CAPSULE_COUNT = (24, 24)  # trimesh (latitude, longitude) segments
_SPHERE_SUBDIVISIONS = 3  # icosphere: 642 vertices; its poles hit the exact radius


def link_node_name(prefix: str, link_name: str) -> str:
    """The scene-node name of one link of the character drawn under `prefix`."""
    return f"{prefix}/{link_name}"


def link_color(link_name: str) -> Rgb:
    """The default colour of a link, from the palette above."""
    if link_name.startswith("right_"):
        return RIGHT_COLOR
    if link_name.startswith("left_"):
        return LEFT_COLOR
    return HEAD_COLOR if link_name == "head" else TORSO_COLOR


def geom_mesh(geom: Geom) -> trimesh.Trimesh:
    """A triangle mesh of one collision shape, in its link's frame [m]."""
    if geom.kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=_SPHERE_SUBDIVISIONS, radius=geom.size[0])
    elif geom.kind == "capsule":
        radius, half_length = geom.size
        # trimesh's capsule runs along z and its `height` spans the two hemisphere centres,
        # as MuJoCo's half length does.
        mesh = trimesh.creation.capsule(height=2 * half_length, radius=radius,
                                        count=_CAPSULE_COUNT)
    elif geom.kind == "box":
        mesh = trimesh.creation.box(extents=2 * np.asarray(geom.size))
        # Unshared corners, so the browser's computed vertex normals give flat faces rather
        # than a box shaded like a blob.
        mesh.unmerge_vertices()
    else:
        raise ValueError(f"unknown geom kind {geom.kind!r}")
    mesh.apply_translation(geom.pos)
    return mesh


def link_mesh(link: Link) -> trimesh.Trimesh:
    """All collision shapes of a link as one mesh in the link frame (a forearm is a capsule
    and a hand sphere)."""
    return trimesh.util.concatenate([geom_mesh(g) for g in link.geoms])


class HumanoidDrawer:
    """One character in a Viser scene: a frame node `prefix` with one mesh child per link.

    The link nodes hold world poses (they are siblings, not a kinematic tree), so `update`
    takes forward kinematics' output directly.
    """

    def __init__(
        self,
        server: viser.ViserServer | viser.ClientHandle,
        prefix: str = HUMANOID_PREFIX,
        color: Rgb | None = None,
        opacity: float | None = None,
        skeleton: Skeleton = SKELETON,
    ) -> None:
        """Add the character's nodes to `server`'s scene (every link at the origin until the
        first `update`).

        Args:
            server: the Viser server whose (shared) scene the character lives in, or one
                client (browser tab), whose own scene only that tab sees.
            prefix: scene-tree name of the character's root node; unique per character.
            color: one sRGB colour for every link; None for the per-part palette.
            opacity: 0 (invisible) to 1; None for opaque. Translucent characters neither
                cast nor receive shadows (a ghost should not darken the floor).
        """
        self._server = server
        self.prefix = prefix
        self.skeleton = skeleton
        self._root = server.scene.add_frame(prefix, show_axes=False)
        solid = opacity is None
        self.handles: tuple[viser.MeshHandle, ...] = tuple(
            server.scene.add_mesh_simple(
                link_node_name(prefix, link.name),
                vertices=mesh.vertices,
                faces=mesh.faces,
                color=color or link_color(link.name),
                opacity=opacity,
                cast_shadow=solid,
                receive_shadow=solid,
            )
            for link, mesh in ((k, link_mesh(k)) for k in skeleton.links)
        )

    @property
    def node_names(self) -> tuple[str, ...]:
        """Scene-node names of the links, in skeleton order."""
        return tuple(h.name for h in self.handles)

    def update(self, link_pos: np.ndarray, link_rot: np.ndarray) -> None:
        """Pose every link at once (one atomic message batch, so no frame mixes two poses).

        Args:
            link_pos: (13, 3) [m] link origins in the world.
            link_rot: (13, 4) wxyz unit quaternions, link to world.
        """
        n = self.skeleton.num_links
        link_pos, link_rot = np.asarray(link_pos), np.asarray(link_rot)
        if link_pos.shape != (n, 3) or link_rot.shape != (n, 4):
            raise ValueError(f"expected link_pos ({n}, 3) and link_rot ({n}, 4), "
                             f"got {link_pos.shape} and {link_rot.shape}")
        with self._server.atomic():
            for handle, pos, rot in zip(self.handles, link_pos, link_rot, strict=True):
                handle.position = pos
                handle.wxyz = rot

    @property
    def visible(self) -> bool:
        """Whether the character is shown (hiding the root hides every link)."""
        return self._root.visible

    @visible.setter
    def visible(self, visible: bool) -> None:
        self._root.visible = visible

    def remove(self) -> None:
        """Take the character out of the scene; the drawer is unusable afterwards."""
        for handle in self.handles:
            handle.remove()
        self._root.remove()


def setup_stage(server: viser.ViserServer) -> viser.GridHandle:
    """+Z up, lights, and an endless light floor with a 0.5 m / 1 m grid.

    Lighting is Viser's default key light (casting shadows) plus a sky/floor hemisphere fill
    instead of Viser's default environment map: the map is an image each browser fetches
    after connecting, so pictures taken early and late differed, and without it the scene
    looks the same from the first frame.

    The floor follows the camera and fades out with distance, so it never ends however far
    a clip travels (10 s of running covers 29 m).

    Returns:
        The floor's handle (node `GROUND_NODE`).
    """
    server.scene.set_up_direction("+z")
    server.scene.configure_default_lights(enabled=True, cast_shadow=True)
    server.scene.configure_environment_map(None)
    server.scene.add_light_hemisphere(FILL_LIGHT_NODE, sky_color=SKY_LIGHT_COLOR,
                                      ground_color=GROUND_LIGHT_COLOR, intensity=3.0)
    return server.scene.add_grid(
        GROUND_NODE,
        plane="xy",
        infinite_grid=True,
        fade_distance=FLOOR_FADE_DISTANCE,
        cell_size=0.5,
        cell_color=GRID_CELL_COLOR,
        section_size=1.0,
        section_color=GRID_SECTION_COLOR,
        plane_color=FLOOR_COLOR,
        plane_opacity=1.0,
        shadow_opacity=0.25,
    )
