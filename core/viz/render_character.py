"""A still PNG of the humanoid, rendered by the real Viser client in headless Chromium.

    python -m core.viz.render_character docs/images/humanoid.png
    python -m core.viz.render_character docs/images/walk.png --clip walk --frame 10

Serves the scene on a free loopback port, points a one-shot `chromium --screenshot` at it
(WebGL through SwiftShader, see /work/shared/VISER_NOTES.md) and checks that the picture is
not blank, so docs images always show what `make demo` shows.
"""

from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import viser
from PIL import Image

from core.character.kinematics import collider_z_extent, forward_kinematics
from core.character.skeleton import SKELETON
from core.data.library import load_library
from core.viz.humanoid import HumanoidDrawer, setup_stage

# Flags that make WebGL work headless (SwiftShader); --virtual-time-budget lets the page
# load, connect and draw before the screenshot, without it the PNG is blank.
CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
    "--disable-quic", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--hide-scrollbars",
    "--virtual-time-budget=20000",
)
# Camera relative to the character's root (x forward, y left): in front, to its right and a
# little above, a 3/4 view. With a 40 deg vertical field of view at 3.4 m the frame is
# about 2.5 m tall: the 1.62 m body with room for the floor around it.
CAMERA_OFFSET = np.array([2.6, -2.0, 0.45])
LOOK_AT_HEIGHT = 0.8  # [m], about the body's middle
FOV_DEG = 40.0
HIDE_OVERLAYS_CSS = (
    '.mantine-Notifications-root, [data-testid="floating-panel"] { display: none !important; }'
)
MIN_PIXEL_STD = 5.0  # a blank (single colour) page has std 0; a character scene about 40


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
    (13, 3) [m] and (13, 4) wxyz, with the camera set up for a portrait."""
    port = free_loopback_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    if server.get_port() != port:
        server.stop()
        raise SystemExit(f"port {port} was taken before Viser bound it; try again")
    # No GUI in a still: hide the logo, and with a style sheet (the only handle Viser offers
    # on client-side overlays) the control panel and the "software WebGL" notification.
    server.gui.configure_theme(show_logo=False, show_share_button=False)
    server.gui.add_html(f"<style>{HIDE_OVERLAYS_CSS}</style>")
    setup_stage(server)
    HumanoidDrawer(server).update(link_pos, link_rot)
    target = np.array([link_pos[0, 0], link_pos[0, 1], LOOK_AT_HEIGHT])
    server.initial_camera.fov = np.deg2rad(FOV_DEG)
    server.initial_camera.look_at = target
    server.initial_camera.position = target + CAMERA_OFFSET
    return server


def screenshot(url: str, out: Path, width: int, height: int, timeout_s: float) -> None:
    """Load `url` in headless Chromium and write a `width` x `height` PNG to `out`."""
    with tempfile.TemporaryDirectory(prefix="chromium-profile-") as profile:
        cmd = [find_chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
               f"--window-size={width},{height}", f"--screenshot={out.resolve()}", url]
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s,
                                check=False)
    if result.returncode != 0 or not out.exists():
        raise RuntimeError(f"chromium failed (exit {result.returncode}):\n{result.stderr[-2000:]}")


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
    parser.add_argument("--timeout", type=float, default=120.0, help="Chromium limit [s]")
    args = parser.parse_args(argv)

    link_pos, link_rot = clip_pose(args.clip, args.frame) if args.clip else standing_pose()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.unlink(missing_ok=True)  # so a stale image never passes for a new one
    server = serve_character(link_pos, link_rot)
    try:
        screenshot(f"http://127.0.0.1:{server.get_port()}/", args.out, args.width,
                   args.height, args.timeout)
    finally:
        server.stop()
    std = check_not_blank(args.out)
    print(f"wrote {args.out} ({args.width}x{args.height}, pixel std {std:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
