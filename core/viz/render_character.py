"""A still PNG of the humanoid, rendered by the real Viser client in headless Chromium.

    python -m core.viz.render_character docs/images/humanoid.png
    python -m core.viz.render_character docs/images/walk.png --clip walk --frame 18

Serves the scene on a free loopback port, opens it in headless Chromium (WebGL through
SwiftShader), asks that client for a render of its 3D view and checks that the picture is
not blank, so docs images always show what `make demo` shows.

Why not a one-shot `chromium --screenshot --virtual-time-budget=...`: on a busy machine it
hung past a 60-120 s timeout in about a third of the runs, and it captured the page in
whatever state it had reached, so the same scene came out in different colours from run to
run. Asking the connected client for renders until two agree is bounded and repeatable.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import viser
from PIL import Image

from core.character.kinematics import collider_z_extent, forward_kinematics
from core.character.skeleton import SKELETON
from core.data.library import load_library
from core.viz.humanoid import HumanoidDrawer, setup_stage

# Flags that make WebGL work in headless Chromium (SwiftShader), without any of its
# background network traffic, see /work/shared/VISER_NOTES.md.
CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
    "--disable-quic", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--hide-scrollbars",
)
# The client renders at twice the requested size and scales down, i.e. anti-aliased; a
# fixed ratio also keeps Viser's adaptive resolution from changing the picture mid-capture.
PAGE_QUERY = "?fixedDpr=2"
# Camera relative to the character's root (x forward, y left): in front, to its right and a
# little above, a 3/4 view. With a 40 deg vertical field of view at 3.3 m the frame is
# about 2.5 m tall: the 1.62 m body with room for the floor around it.
CAMERA_OFFSET = np.array([2.1, -2.5, 0.45])
LOOK_AT_HEIGHT = 0.8  # [m], about the body's middle
FOV_DEG = 40.0
BACKGROUND = np.array([255.0, 255.0, 255.0])  # behind the floor; the viewer's white
MIN_PIXEL_STD = 5.0  # a page that drew nothing is one colour (std 0); the scene is about 40


def standing_pose() -> tuple[np.ndarray, np.ndarray]:
    """Link frames (13, 3), (13, 4) of the zero pose (upright, arms down) with the feet on
    the floor: the root is raised by the lowest point of the collision shapes."""
    q = np.zeros(SKELETON.q_size)
    q[3] = 1.0  # identity root quaternion (wxyz)
    pos, rot = forward_kinematics(q)
    q[2] = -collider_z_extent(pos, rot)[0].min()
    return forward_kinematics(q)


def clip_pose(clip: str, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """Link frames (13, 3), (13, 4) of one frame of a library clip."""
    motion = load_library().motion(clip)
    if not 0 <= frame < motion.num_frames:
        raise SystemExit(f"--frame {frame} is outside {clip!r} (0..{motion.num_frames - 1})")
    return motion.link_pos[frame], motion.link_rot[frame]


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def find_chromium() -> str:
    """Path of the Chromium binary (Debian's `chromium` package)."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    raise SystemExit("Chromium not found: install it with `apt-get install -y chromium`")


def serve_character(link_pos: np.ndarray, link_rot: np.ndarray) -> viser.ViserServer:
    """A Viser server on a free loopback port showing the character posed by the link frames
    (13, 3) [m] and (13, 4) wxyz, with the initial camera set up for a portrait."""
    port = free_loopback_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    if server.get_port() != port:
        server.stop()
        raise SystemExit(f"port {port} was taken before Viser bound it; try again")
    setup_stage(server)
    HumanoidDrawer(server).update(link_pos, link_rot)
    target = np.array([link_pos[0, 0], link_pos[0, 1], LOOK_AT_HEIGHT])
    server.initial_camera.fov = np.deg2rad(FOV_DEG)
    server.initial_camera.look_at = target
    server.initial_camera.position = target + CAMERA_OFFSET
    return server


def wait_for_client(server: viser.ViserServer, browser: subprocess.Popen,
                    deadline: float) -> viser.ClientHandle:
    """The first client to connect (Viser reports it once the page has sent its camera),
    failing early if the browser dies first."""
    while time.monotonic() < deadline:
        clients = server.get_clients()
        if clients:
            return next(iter(clients.values()))
        if browser.poll() is not None:
            raise RuntimeError(f"chromium exited with code {browser.returncode}")
        time.sleep(0.2)
    raise TimeoutError("chromium did not connect to the Viser server in time")


def settled_render(client: viser.ClientHandle, width: int, height: int,
                   deadline: float) -> np.ndarray:
    """The client's canvas (height, width, 3) uint8 once two renders in a row agree.

    Scene messages are applied before a render request, but meshes mount over a few frames,
    so the first capture can still be empty; a repeated identical one is final.
    """
    previous = None
    while (remaining := deadline - time.monotonic()) > 0:
        rgba = client.get_render(height, width, transport_format="png", timeout=remaining)
        alpha = rgba[..., 3:] / 255.0
        rgb = np.round(rgba[..., :3] * alpha + BACKGROUND * (1.0 - alpha)).astype(np.uint8)
        if previous is not None and np.array_equal(rgb, previous) and rgb.std() >= MIN_PIXEL_STD:
            return rgb
        previous = rgb
    raise TimeoutError("the rendered scene did not settle in time")


def capture(server: viser.ViserServer, width: int, height: int, timeout_s: float) -> np.ndarray:
    """Open the server's page in headless Chromium and grab the 3D view (height, width, 3)
    uint8 (Viser's own render request: the canvas alone, no GUI panel or notifications)."""
    deadline = time.monotonic() + timeout_s
    url = f"http://127.0.0.1:{server.get_port()}/{PAGE_QUERY}"
    with (tempfile.TemporaryDirectory(prefix="chromium-profile-",
                                      ignore_cleanup_errors=True) as profile,
          tempfile.TemporaryFile() as log):
        # The window is larger than the capture: a render may not exceed the page size.
        cmd = [find_chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
               f"--window-size={width + 100},{height + 200}", url]
        # Its own session, so the browser and all its helper processes end together.
        browser = subprocess.Popen(cmd, stdout=log, stderr=log, start_new_session=True)
        try:
            client = wait_for_client(server, browser, deadline)
            return settled_render(client, width, height, deadline)
        except (RuntimeError, TimeoutError):
            log.seek(0)
            print(log.read().decode(errors="replace")[-3000:], file=sys.stderr)
            raise
        finally:
            end_process_group(browser)


def end_process_group(leader: subprocess.Popen, grace_s: float = 10.0) -> None:
    """Stop a process started with `start_new_session=True` and every process in its group
    (Chromium's renderer and GPU helpers): SIGTERM, then SIGKILL after `grace_s` [s], each
    time waiting until the whole group is gone."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(leader.pid, sig)
        deadline = time.monotonic() + grace_s
        while time.monotonic() < deadline:
            leader.poll()  # reap the leader: as a zombie it would keep the group alive
            try:
                os.killpg(leader.pid, 0)  # signal 0: only asks whether the group exists
            except ProcessLookupError:
                return
            time.sleep(0.1)
    raise RuntimeError(f"chromium's process group {leader.pid} survived SIGKILL")


def check_not_blank(path: Path) -> float:
    """The pixel standard deviation of the PNG at `path` (0-255 scale); raises if the image
    is (nearly) one colour, which is what a page that never drew WebGL looks like."""
    pixels = np.asarray(Image.open(path).convert("RGB"), dtype=np.float64)
    std = float(pixels.std())
    if std < MIN_PIXEL_STD:
        raise RuntimeError(f"{path} looks blank (pixel std {std:.2f} < {MIN_PIXEL_STD})")
    return std


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Render the humanoid to a PNG via Viser.")
    parser.add_argument("out", type=Path, help="PNG to write, e.g. docs/images/humanoid.png")
    parser.add_argument("--clip", default=None, help="library clip to pose (default: standing)")
    parser.add_argument("--frame", type=int, default=0, help="frame of --clip (30 fps)")
    parser.add_argument("--width", type=int, default=1200)
    parser.add_argument("--height", type=int, default=900)
    parser.add_argument("--timeout", type=float, default=120.0, help="capture limit [s]")
    args = parser.parse_args(argv)

    link_pos, link_rot = clip_pose(args.clip, args.frame) if args.clip else standing_pose()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.unlink(missing_ok=True)  # so a stale image never passes for a new one
    # Chromium opens speculative connections and drops them unused; websockets would log a
    # traceback for each.
    logging.getLogger("websockets.server").setLevel(logging.CRITICAL)
    server = serve_character(link_pos, link_rot)
    try:
        image = capture(server, args.width, args.height, args.timeout)
    finally:
        server.stop()
    Image.fromarray(image).save(args.out)
    std = check_not_blank(args.out)
    print(f"wrote {args.out} ({args.width}x{args.height}, pixel std {std:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
