"""Kinematic playback of the motion library in the browser (`make demo`).

    python -m core.viz.play_clip [--clip walk] [--port 8080] [--host 127.0.0.1] [--seconds 10]

Starts a Viser server and loops a clip at its 30 fps, driven by wall-clock time. The panel
picks any of the 40 clips (mirrored ones included), pauses, changes the speed, and can keep
the camera following the character. Nothing is simulated: this shows the reference data
exactly as forward kinematics poses it.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import numpy as np
import viser

from core.data.library import MotionLibrary, load_library
from core.data.motion import Motion
from core.viz.humanoid import HumanoidDrawer, setup_stage

TICK_S = 1.0 / 60.0  # loop period [s]: twice the clip rate, so frames change on time
# A new tab's camera relative to the character's root: front-right and above, 4 m away.
CAMERA_OFFSET = np.array([2.4, -2.9, 0.8])
LOOK_AT_HEIGHT = 0.9  # [m]
FOV_DEG = 50.0
# A new tab first reports the browser's default camera, before ours reaches it; following
# from those stale reports would throw our framing away, so a tab is followed only after
# this long [s].
FOLLOW_GRACE_S = 1.0


class ClipPlayer:
    """The playback state and its GUI panel; `advance` is called from one animation loop,
    the GUI callbacks from Viser's threads (hence the lock)."""

    def __init__(self, server: viser.ViserServer, library: MotionLibrary, clip: str,
                 seconds: float) -> None:
        """Args:
            clip: the clip to start with (a name in `library.names`).
            seconds: how long a looping clip runs (cycle after cycle, travelling on) before
                playback starts over; one-shot clips play once per loop.
        """
        self._server = server
        self._library = library
        self._seconds = seconds
        self._drawer = HumanoidDrawer(server)
        self._lock = threading.Lock()
        self._motions: dict[str, Motion] = {}
        self._follow_from: dict[int, float] = {}  # client id -> time.monotonic() to follow

        gui = server.gui
        gui.add_markdown("**Motion library**: kinematic playback. The character's right "
                         "side is orange, its left side blue.")
        self._clip = gui.add_dropdown("Clip", library.names, initial_value=clip)
        self._playing = gui.add_checkbox("Play", initial_value=True)
        self._speed = gui.add_slider("Speed", min=0.1, max=3.0, step=0.05, initial_value=1.0)
        self._follow = gui.add_checkbox("Follow camera", initial_value=True,
                                        hint="Keep the camera's view on the character")
        restart = gui.add_button("Restart")
        self._frame_text = gui.add_text("Frame", initial_value="", disabled=True)
        self._time_text = gui.add_text("Time", initial_value="", disabled=True)

        self._clip.on_update(lambda _: self._select(self._clip.value))
        restart.on_click(lambda _: self._select(self._clip.value))
        self._select(clip)
        server.initial_camera.fov = np.deg2rad(FOV_DEG)
        server.on_client_connect(self._frame_new_client)
        server.on_client_disconnect(lambda c: self._follow_from.pop(c.client_id, None))

    def _motion(self, name: str) -> Motion:
        if name not in self._motions:
            seconds = self._seconds if self._library.is_loop(name) else None
            self._motions[name] = self._library.motion(name, seconds)
        return self._motions[name]

    def _select(self, name: str) -> None:
        """Start clip `name` from its first frame."""
        with self._lock:
            self._motion_now = self._motion(name)
            self._time = 0.0
            self._shown_frame = -1
            target = self._view_target(self._motion_now.link_pos[0, 0])
        # What "reset view" goes back to; open tabs keep their camera.
        self._server.initial_camera.look_at = target
        self._server.initial_camera.position = target + CAMERA_OFFSET

    @staticmethod
    def _view_target(root: np.ndarray) -> np.ndarray:
        """The point (3,) [m] a camera framing the character at root position `root` aims at."""
        return np.array([root[0], root[1], LOOK_AT_HEIGHT])

    def _frame_new_client(self, client: viser.ClientHandle) -> None:
        """Aim a new tab's camera at the character where it is now, then follow it."""
        with self._lock:
            frame = max(self._shown_frame, 0)
            target = self._view_target(self._motion_now.link_pos[frame, 0])
        with client.atomic():
            client.camera.fov = np.deg2rad(FOV_DEG)
            # Position first: setting it also shifts look_at, which is then set exactly.
            client.camera.position = target + CAMERA_OFFSET
            client.camera.look_at = target
        self._follow_from[client.client_id] = time.monotonic() + FOLLOW_GRACE_S

    def advance(self, dt: float) -> None:
        """Move playback on by `dt` seconds of wall time and redraw if the frame changed."""
        with self._lock:
            motion = self._motion_now
            if self._playing.value:
                period = motion.num_frames / motion.fps  # the last frame shows for 1/fps
                self._time = (self._time + dt * self._speed.value) % period
            frame = min(int(self._time * motion.fps), motion.num_frames - 1)
            if frame == self._shown_frame:
                return
            self._shown_frame = frame
        self._drawer.update(motion.link_pos[frame], motion.link_rot[frame])
        self._frame_text.value = f"{frame} / {motion.num_frames - 1}"
        self._time_text.value = f"{frame / motion.fps:.2f} / {motion.duration:.2f} s"
        if self._follow.value:
            self._follow_root(motion.link_pos[frame, 0])

    def _follow_root(self, root: np.ndarray) -> None:
        """Slide every open tab's camera so it looks at the root (x, y), keeping the tab's
        own view direction, distance and look-at height (so orbiting still works)."""
        now = time.monotonic()
        for client in self._server.get_clients().values():
            if now < self._follow_from.get(client.client_id, np.inf):
                continue
            camera = client.camera
            # Absolute, from the root, not incremental: camera echoes from the browser lag
            # our writes, and adding deltas onto a stale echo would make the view drift.
            target = np.array([root[0], root[1], camera.look_at[2]])
            with client.atomic():
                camera.position = target + (camera.position - camera.look_at)


def start_server(host: str, port: int) -> viser.ViserServer:
    """A Viser server on exactly `host:port` (Viser would silently take the next free port,
    and then the printed URL and any bookmark would point at something else)."""
    server = viser.ViserServer(host=host, port=port, verbose=False)
    if server.get_port() != port:
        taken = server.get_port()
        server.stop()
        raise SystemExit(f"port {port} on {host} is in use (Viser fell back to {taken}); "
                         f"stop the other server or pass --port")
    return server


def main(argv: list[str] | None = None) -> int:
    library = load_library()
    parser = argparse.ArgumentParser(description="Play motion-library clips in Viser.")
    parser.add_argument("--clip", default="walk", choices=library.names, metavar="NAME",
                        help="clip to start with (default: walk)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default: loopback only)")
    parser.add_argument("--port", type=int, default=8080)
    parser.add_argument("--seconds", type=float, default=10.0,
                        help="length of a looping clip before playback restarts [s]")
    args = parser.parse_args(argv)

    server = start_server(args.host, args.port)
    setup_stage(server)
    player = ClipPlayer(server, library, args.clip, args.seconds)
    print(f"Viser: http://{args.host}:{server.get_port()}  (Ctrl+C to stop)", flush=True)
    try:
        last = time.perf_counter()
        while True:
            now = time.perf_counter()
            player.advance(now - last)
            last = now
            time.sleep(max(0.0, TICK_S - (time.perf_counter() - now)))
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
