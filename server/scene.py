"""The Viser scene: every browser tab gets its own simulated character and live session.

The stage (floor, lights) is shared by all tabs; everything else is client-scoped (Viser
1.1.1's `ClientHandle.scene` / `.gui`): a tab sees only its own character, ghost, plan path
and flags, and has its own panel. A tab counts against the session cap like a websocket;
a tab that finds the cap full is told so in its panel and gets no character.

In a tab: type an instruction and press Enter (or Run); click the ground to drop numbered
flags, which the character visits in order; Push throws the 2 kg box at it; Reset puts it
back at the origin; "Show plan" draws the plan being tracked as a translucent ghost (the
planned pose of the current frame) and its root path on the ground.

Node names of the scene (besides the humanoid's, from core.viz.humanoid) are defined here.
"""

from __future__ import annotations

import logging
import threading
import time
import warnings
from collections import deque

import numpy as np
import trimesh
import viser

from core.actor.session import Frame, Session
from core.character.mjcf import PROJECTILE_HALF_SIZE
from core.viz.humanoid import (
    GHOST_COLOR,
    GHOST_OPACITY,
    GHOST_PREFIX,
    HUMANOID_PREFIX,
    HumanoidDrawer,
    setup_stage,
)
from server.schemas import InputError, Limits
from server.sessions import LiveSession, SessionCapError, SessionManager
from server.settings import FPS, Settings

log = logging.getLogger(__name__)

# A closed tab's session draws until Viser reports the disconnect (a frame or two later);
# Viser warns about each of those updates, which are harmless.
warnings.filterwarnings("ignore", message="Queued a .* on a closed connection")

FLAGS_NODE = "/flags"
BOX_NODE = "/box"  # the thrown box, shown while it is simulated (after Push)
BOX_COLOR = (186, 140, 82)
PLAN_PATH_NODE = "/plan_path"
FLAG_COLOR = (220, 36, 52)  # sRGB: flags still to visit (no part of the humanoid is red)
REACHED_FLAG_COLOR = (140, 140, 140)
FLAG_HEIGHT_M = 1.0
DEFAULT_INSTRUCTION = "a person walks forward"
STATUS_EVERY_FRAMES = FPS // 2  # status line refresh
# A click whose ray passes this close to a link origin, before reaching the ground, hit the
# character rather than the floor (Viser reports clicks on meshes as scene clicks too).
CHARACTER_CLICK_RADIUS_M = 0.2
# Camera of a new tab relative to the character's root: front-right and above, 4 m away.
CAMERA_OFFSET = np.array([2.4, -2.9, 0.8])
LOOK_AT_HEIGHT_M = 0.9
FOV_DEG = 50.0
# A new tab first reports the browser's default camera; follow it only after ours arrived.
FOLLOW_GRACE_S = 1.0


def flag_mesh() -> trimesh.Trimesh:
    """A pole with a pennant at the top, standing on z = 0 [m]."""
    pole = trimesh.creation.cylinder(radius=0.025, height=FLAG_HEIGHT_M, sections=16)
    pole.apply_translation((0.0, 0.0, FLAG_HEIGHT_M / 2))
    pennant = trimesh.creation.box(extents=(0.34, 0.03, 0.22))
    pennant.apply_translation((0.17, 0.0, FLAG_HEIGHT_M - 0.13))
    base = trimesh.creation.cylinder(radius=0.12, height=0.02, sections=24)
    base.apply_translation((0.0, 0.0, 0.01))
    return trimesh.util.concatenate([pole, pennant, base])


def ground_hit(origin: np.ndarray, direction: np.ndarray,
               link_pos: np.ndarray) -> np.ndarray | None:
    """Where a click ray meets the ground z = 0, as (x, y) [m]; None if it points up or
    passes within CHARACTER_CLICK_RADIUS_M of a link of the character (13, 3) first."""
    if direction[2] >= -1e-6:
        return None
    t_ground = -origin[2] / direction[2]
    if t_ground <= 0:
        return None
    along = np.clip((link_pos - origin) @ direction / (direction @ direction), 0.0, t_ground)
    closest = origin + along[:, None] * direction
    if np.min(np.linalg.norm(closest - link_pos, axis=1)) < CHARACTER_CLICK_RADIUS_M:
        return None
    return (origin + t_ground * direction)[:2]


class Route:
    """A tab's flags as numbered on screen, and which of them the session is heading for.

    The session only holds the flags not yet reached when they were last sent (sending all
    of them would restart the visit at flag 1), so its flag indices are offset; commands
    apply a step later, so each sent route's offset waits in a queue until the session's
    "planning" event for it shows it took effect.
    """

    def __init__(self) -> None:
        self.points: list[np.ndarray] = []
        self.reached: list[bool] = []
        self._epoch = 0  # bumped by clear(): events of older routes are ignored
        self._sent: deque[tuple[int, int]] = deque()  # (epoch, offset) not yet applied
        self._applied = (0, 0)

    def add(self, xy: np.ndarray) -> list[np.ndarray]:
        """Add a flag; returns the points to send to the session."""
        self.points.append(xy)
        self.reached.append(False)
        offset = self.reached.index(False)
        self._sent.append((self._epoch, offset))
        return self.points[offset:]

    def clear(self) -> None:
        self.points, self.reached = [], []
        self._epoch += 1
        self._sent.append((self._epoch, 0))

    def route_applied(self) -> None:
        """The session applied the oldest route sent."""
        if self._sent:
            self._applied = self._sent.popleft()

    def shown_index(self, session_index: int | None) -> int | None:
        """The on-screen index (0-based) of a session flag index of the applied route."""
        epoch, offset = self._applied
        if session_index is None or epoch != self._epoch:
            return None
        index = offset + session_index
        return index if index < len(self.points) else None


class Tab:
    """One browser tab: its character, ghost, flags, panel and live session."""

    def __init__(self, client: viser.ClientHandle, sessions: SessionManager,
                 limits: Limits) -> None:
        self.client = client
        self._sessions = sessions
        self._limits = limits
        self._lock = threading.Lock()
        self._route = Route()
        self._flag_handles: list[tuple[viser.MeshHandle, viser.LabelHandle]] = []
        self._flag_mesh = flag_mesh()
        self._link_pos = np.zeros((13, 3))
        self._follow_from = time.monotonic() + FOLLOW_GRACE_S
        self._notice = ""
        # First the session: a tab that finds the cap full gets nothing else.
        self.live: LiveSession = sessions.open("viser", self._on_frame, self._on_error)
        try:
            self._build(client)
        except BaseException:
            sessions.close(self.live)
            raise
        self.live.start()

    def _build(self, client: viser.ClientHandle) -> None:
        """The tab's scene nodes, panel and click handler."""
        self.character = HumanoidDrawer(client, HUMANOID_PREFIX)
        self.ghost = HumanoidDrawer(client, GHOST_PREFIX, color=GHOST_COLOR,
                                    opacity=GHOST_OPACITY)
        self.ghost.visible = False
        self._box = client.scene.add_box(BOX_NODE, color=BOX_COLOR,
                                         dimensions=(2 * PROJECTILE_HALF_SIZE,) * 3,
                                         visible=False)
        self._build_panel()
        self._frame_camera(np.zeros(3))
        client.scene.on_click()(self._on_click)

    @property
    def session(self) -> Session:
        return self.live.session

    def _build_panel(self) -> None:
        gui = self.client.gui
        gui.add_markdown("**InsActor**: type what the character should do and press Enter. "
                         "Click the ground to drop flags; it walks to them in order.")
        with gui.add_form(None) as form:
            self._text = gui.add_text("Instruction", initial_value=DEFAULT_INSTRUCTION)
        form.on_submit(lambda _: self._instruct())
        gui.add_button("Run", icon=viser.Icon.PLAYER_PLAY).on_click(lambda _: self._instruct())
        gui.add_button("Clear flags").on_click(lambda _: self._clear_flags())
        gui.add_button("Push", hint="Throw a 2 kg box at the character").on_click(
            lambda _: self.session.push())
        gui.add_button("Reset", hint="Stand the character at the origin again").on_click(
            lambda _: self.session.reset())
        self._show_plan = gui.add_checkbox("Show plan", initial_value=False,
                                           hint="The planned pose now (ghost) and path")
        self._show_plan.on_update(lambda _: self._toggle_plan())
        self._follow = gui.add_checkbox("Follow camera", initial_value=True)
        self._status = gui.add_markdown("Starting...")

    # GUI callbacks (Viser's threads).
    def _instruct(self) -> None:
        try:
            text = self._limits.instruction(self._text.value)
        except InputError as error:
            self._notice = f"Instruction {error.message}."
            return
        self._notice = ""
        self.session.instruct(text)

    def _on_click(self, event: viser.SceneClickEvent) -> None:
        with self._lock:
            hit = ground_hit(np.asarray(event.ray_origin), np.asarray(event.ray_direction),
                             self._link_pos)
            if hit is None:
                return
            if len(self._route.points) >= self._limits.max_waypoints:
                self._notice = f"At most {self._limits.max_waypoints} flags: clear them first."
                return
            try:
                self._limits.waypoints([(float(hit[0]), float(hit[1]))])
            except InputError as error:
                self._notice = f"That point is too far out: {error.message}."
                return
            self._notice = ""
            points = self._route.add(hit)
            self._add_flag_node(len(self._route.points) - 1, hit)
            # Under the lock: the session must get routes in the order Route queued them.
            self.session.set_waypoints([(float(p[0]), float(p[1])) for p in points])

    def _add_flag_node(self, index: int, xy: np.ndarray) -> None:
        name = f"{FLAGS_NODE}/{index}"
        position = (float(xy[0]), float(xy[1]), 0.0)
        mesh = self.client.scene.add_mesh_simple(
            f"{name}/pole", vertices=self._flag_mesh.vertices, faces=self._flag_mesh.faces,
            color=FLAG_COLOR, position=position)
        label = self.client.scene.add_label(
            f"{name}/number", str(index + 1), position=(position[0], position[1],
                                                        FLAG_HEIGHT_M + 0.15),
            anchor="bottom-center")
        self._flag_handles.append((mesh, label))

    def _clear_flags(self) -> None:
        with self._lock:
            self._route.clear()
            for mesh, label in self._flag_handles:
                mesh.remove()
                label.remove()
            self._flag_handles = []
            self.session.set_waypoints([])

    def _toggle_plan(self) -> None:
        shown = self._show_plan.value
        self.ghost.visible = shown
        if shown:
            self._draw_plan_path()
        else:
            self.client.scene.remove_by_name(PLAN_PATH_NODE)

    # Stepping thread.
    def _on_frame(self, frame: Frame) -> None:
        self._link_pos = frame.link_pos
        self.character.update(frame.link_pos, frame.link_rot)
        if frame.box is not None:
            self._box.position, self._box.wxyz = frame.box
        if self._box.visible != (frame.box is not None):
            self._box.visible = frame.box is not None
        new_plan = False
        with self._lock:
            for event in frame.events:
                if event["type"] == "planning" and event.get("reason") == "waypoints":
                    self._route.route_applied()
                elif event["type"] == "flag_reached":
                    shown = self._route.shown_index(event["index"])
                    if shown is not None and not self._route.reached[shown]:
                        self._route.reached[shown] = True
                        self._flag_handles[shown][0].color = REACHED_FLAG_COLOR
                new_plan |= event["type"] == "plan"
        if self._show_plan.value:
            self._draw_ghost()
            if new_plan:
                self._draw_plan_path()
        if self._follow.value and time.monotonic() >= self._follow_from:
            self._follow_root(frame.q[:3])
        if frame.index % STATUS_EVERY_FRAMES == 0:
            self._update_status(frame)

    def _on_error(self, message: str) -> None:
        self._notice = message

    def _draw_ghost(self) -> None:
        plan = self.session.plan
        if plan is None:
            return
        cursor = self.session.plan_cursor  # the plan frame the tracker aimed at in this step
        links = plan.targets.links
        self.ghost.update(links.pos[cursor], links.rot[cursor])

    def _draw_plan_path(self) -> None:
        plan = self.session.plan
        if plan is None:
            return
        path = np.column_stack([plan.q[:, :2], np.full(len(plan.q), 0.02)])
        segments = np.stack([path[:-1], path[1:]], axis=1)
        self.client.scene.add_line_segments(PLAN_PATH_NODE, segments, colors=GHOST_COLOR,
                                            thickness=0.03)

    def _frame_camera(self, root: np.ndarray) -> None:
        target = np.array([root[0], root[1], LOOK_AT_HEIGHT_M])
        camera = self.client.camera
        with self.client.atomic():
            camera.fov = np.deg2rad(FOV_DEG)
            camera.position = target + CAMERA_OFFSET  # first: it also moves look_at
            camera.look_at = target

    def _follow_root(self, root: np.ndarray) -> None:
        """Slide the camera with the root (x, y), keeping the tab's own view direction."""
        camera = self.client.camera
        target = np.array([root[0], root[1], camera.look_at[2]])
        with self.client.atomic():
            camera.position = target + (camera.position - camera.look_at)

    def _update_status(self, frame: Frame) -> None:
        stats = self.live.stats()
        plan = "planning..." if stats.plan_s is None else f"{stats.plan_s:.2f} s"
        with self._lock:
            shown = self._route.shown_index(frame.flag_index)
            total = len(self._route.points)
        target = "free (no flags)" if shown is None else f"flag {shown + 1} of {total}"
        lines = [f"**Plan** {plan} · **simulation** {stats.sim_speed:.1f}x real time · "
                 f"{stats.fps:.0f} fps", f"**Target** {target}",
                 f"**Doing** {stats.instruction}"]
        if self._notice:
            lines.append(f"**Note** {self._notice}")
        self._status.content = "  \n".join(lines)

    def close(self) -> None:
        self._sessions.close(self.live)


class ViserScene:
    """The Viser server, its shared stage and one `Tab` per connected browser tab."""

    def __init__(self, server: viser.ViserServer, sessions: SessionManager,
                 limits: Limits) -> None:
        self.server = server
        self._sessions = sessions
        self._limits = limits
        self._tabs: dict[int, Tab] = {}
        self._lock = threading.Lock()
        setup_stage(server)
        target = np.array([0.0, 0.0, LOOK_AT_HEIGHT_M])
        server.initial_camera.fov = np.deg2rad(FOV_DEG)
        server.initial_camera.look_at = target
        server.initial_camera.position = target + CAMERA_OFFSET
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)

    @classmethod
    def start(cls, settings: Settings, sessions: SessionManager, limits: Limits) -> ViserScene:
        """Serve on exactly settings.host:viser_port; raises OSError if that port is taken
        (Viser itself would silently move to the next free one)."""
        server = viser.ViserServer(host=settings.host, port=settings.viser_port, verbose=False)
        if server.get_port() != settings.viser_port:
            taken = server.get_port()
            server.stop()
            raise OSError(f"Viser port {settings.viser_port} on {settings.host} is in use "
                          f"(Viser fell back to {taken}); stop the other server or pass "
                          "--viser-port")
        return cls(server, sessions, limits)

    def _connect(self, client: viser.ClientHandle) -> None:
        try:
            tab = Tab(client, self._sessions, self._limits)
        except SessionCapError as full:
            client.gui.add_markdown(f"**No character for this tab.** {full}. Reload the "
                                    "page later.")
            return
        with self._lock:
            self._tabs[client.client_id] = tab
            gone = client.client_id not in self.server.get_clients()
        if gone:  # the tab closed while it was being set up
            self._disconnect(client)

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            tab = self._tabs.pop(client.client_id, None)
        if tab is not None:
            tab.close()

    def stop(self) -> None:
        """Close every tab's session, then the server."""
        with self._lock:
            tabs, self._tabs = list(self._tabs.values()), {}
        for tab in tabs:
            tab.close()
        self.server.stop()
