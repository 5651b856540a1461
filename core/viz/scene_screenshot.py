"""A picture of the live scene for the README: the real server, a browser tab, flags.

    .venv/bin/python -m core.viz.scene_screenshot docs/images/scene.png [--seconds 6]

Starts `python -m server` on free loopback ports (the committed checkpoints), opens the
Viser scene in headless Chromium (`core.viz.cdp`), types an instruction, clicks the ground
twice to drop two flags, lets the character go for a few seconds and saves a screenshot.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from PIL import Image

from core.viz.cdp import Browser
from core.viz.render_character import end_process_group, free_loopback_port

START_TIMEOUT_S = 300.0
INSTRUCTION = "a person walks forward"


def wait_for_health(url: str, server: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise RuntimeError(f"the server exited with code {server.returncode}")
        try:
            with urllib.request.urlopen(url, timeout=2) as reply:
                if reply.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise TimeoutError(f"no answer from {url} after {timeout:.0f} s")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--seconds", type=float, default=6.0, help="motion before the shot")
    args = parser.parse_args(argv)
    api, viser = free_loopback_port(), free_loopback_port()
    server = subprocess.Popen([sys.executable, "-m", "server", "--api-port", str(api),
                               "--viser-port", str(viser)], start_new_session=True,
                              stdout=subprocess.DEVNULL, env=dict(os.environ))
    try:
        wait_for_health(f"http://127.0.0.1:{api}/health", server, START_TIMEOUT_S)
        with Browser(1200, 760) as page:
            page.navigate(f"http://127.0.0.1:{viser}/?fixedDpr=1")
            page.wait_for("""(() => {
                const label = [...document.querySelectorAll('label')]
                    .find((l) => l.textContent.trim() === 'Instruction');
                const input = label && [...document.querySelectorAll('input')]
                    .find((i) => label.compareDocumentPosition(i)
                                 & Node.DOCUMENT_POSITION_FOLLOWING);
                if (!input) return false;
                input.focus(); input.select(); return true; })()""", 120.0)
            page.type_text(INSTRUCTION)
            page.press_enter()
            width, height = page.evaluate("[innerWidth, innerHeight]")
            for x, y in ((0.42, 0.72), (0.22, 0.80)):
                page.click(x * width, y * height)
                time.sleep(0.5)
            time.sleep(args.seconds)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(page.screenshot()).save(args.out)
        print(f"wrote {args.out}")
    finally:
        end_process_group(server)


if __name__ == "__main__":
    main()
