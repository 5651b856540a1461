"""The pages in a real browser: headless Chromium (Debian package `chromium`, driven over
the DevTools protocol, tests/cdp.py) against a real server with the Viser scene.

One browser and one server for the module, to keep it quick: a Viser tab gets a character,
takes an instruction typed into its panel (Enter), drops a flag where the ground is clicked,
and its screenshot shows the humanoid and the red flag; the landing page and ws.html load
and ws.html streams.
"""

from __future__ import annotations

import logging
import shutil
import time

import numpy as np
import pytest
from PIL import Image

from core.viz.cdp import Browser
from core.viz.humanoid import LEFT_COLOR, RIGHT_COLOR, TORSO_COLOR
from server.scene import FLAG_COLOR
from tests.live_server import live_server, loopback_settings

WIDTH, HEIGHT = 960, 640  # window; the page is a little shorter
CANVAS_RIGHT = 600  # [px] Viser's panel floats over the canvas to the right of this
TIMEOUT_S = 90.0  # software WebGL on a busy 2-core machine is slow to draw the first frame
CLICK_WAIT_S = 15.0  # [s] how long a click on the scene is given to become a flag

if shutil.which("chromium") is None:  # `make test` installs it; see the Makefile
    pytest.skip("Chromium is not installed (apt-get install -y chromium)",
                allow_module_level=True)


@pytest.fixture(scope="module")
def served(server_actor):
    # Chromium opens speculative connections and drops them unused; websockets would log a
    # traceback for each.
    logging.getLogger("websockets.server").setLevel(logging.CRITICAL)
    settings = loopback_settings(viser=True, max_sessions=2)
    with live_server(settings, server_actor) as app:
        yield settings, app.state.runtime


@pytest.fixture(scope="module")
def page():
    with Browser(WIDTH, HEIGHT) as browser:
        yield browser


def wait_until(condition, what: str, timeout: float = TIMEOUT_S):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.1)
    raise TimeoutError(f"timed out waiting for {what}")


def colour_mask(image: np.ndarray, rgb: tuple[int, int, int]) -> np.ndarray:
    """Pixels whose hue matches sRGB colour `rgb` under any lighting: the same channel
    proportions (each channel over their sum) within 0.04, and not near black."""
    pixels = image.astype(np.float64)
    total = pixels.sum(axis=-1, keepdims=True)
    target = np.asarray(rgb, np.float64) / sum(rgb)
    close = np.abs(pixels / np.maximum(total, 1) - target).max(axis=-1) < 0.04
    return close & (total[..., 0] > 120)


def test_viser_tab_takes_an_instruction_and_a_flag(served, page: Browser,
                                                    tmp_path) -> None:
    settings, runtime = served
    page.navigate(f"http://{settings.host}:{settings.viser_port}/?fixedDpr=1")
    (tab,) = wait_until(lambda: runtime.sessions.live("viser"), "the tab's session")

    # Type into the panel's instruction box and press Enter.
    text = "a person walks forward slowly"
    page.wait_for("""(() => {  // the first text input after the label "Instruction"
        const label = [...document.querySelectorAll('label')]
            .find((l) => l.textContent.trim() === 'Instruction');
        const input = label && [...document.querySelectorAll('input[type=text], input:not([type])')]
            .find((i) => label.compareDocumentPosition(i) & Node.DOCUMENT_POSITION_FOLLOWING);
        if (!input) return false;
        input.focus(); input.select(); return true; })()""", TIMEOUT_S)
    page.type_text(text)
    page.press_enter()
    wait_until(lambda: tab.session.instruction == text, "the typed instruction")

    # Hold the camera still, so that the flag stays where it is clicked: a camera following
    # the character can leave the flag behind before a slow machine draws it.
    page.wait_for("""(() => {
        const label = [...document.querySelectorAll('label')]
            .find((l) => l.textContent.trim() === 'Follow camera');
        const box = label && [...document.querySelectorAll('input[type=checkbox]')]
            .find((i) => label.compareDocumentPosition(i) & Node.DOCUMENT_POSITION_FOLLOWING);
        if (!box) return false;
        if (box.checked) box.click();
        return !box.checked; })()""", TIMEOUT_S)

    # Click the ground in front of the camera: a flag there. Clicked again while none comes:
    # on CI in session 45 one click never became a flag in 90 s (the test passed alone
    # right after), so a lost click must not fail the test; a lost flag still does.
    width, height = page.evaluate("[innerWidth, innerHeight]")
    deadline = time.monotonic() + TIMEOUT_S
    while True:
        page.click(0.3 * width, 0.85 * height)
        try:
            wait_until(lambda: tab.session.waypoints, "a flag from the click", CLICK_WAIT_S)
            break
        except TimeoutError:
            if time.monotonic() > deadline:
                raise
    x, y = tab.session.waypoints[0]
    assert abs(x) < 10 and abs(y) < 10

    seen: dict[str, object] = {}

    def scene_shows_both() -> bool:
        shot = page.screenshot()[:, :CANVAS_RIGHT]
        flag = colour_mask(shot, FLAG_COLOR).sum()
        body = sum(colour_mask(shot, c).sum() for c in (TORSO_COLOR, RIGHT_COLOR, LEFT_COLOR))
        seen.update(shot=shot, flag=int(flag), body=int(body))
        return flag > 40 and body > 200

    try:
        wait_until(scene_shows_both, "a screenshot with the humanoid and the flag")
    except TimeoutError:
        # Keep what the browser last drew, so that a failure on CI can be looked at.
        Image.fromarray(seen["shot"]).save(tmp_path / "last_screenshot.png")
        state = tab.session
        raise AssertionError(
            f"last screenshot ({tmp_path / 'last_screenshot.png'}): {seen['flag']} flag "
            f"pixels (need > 40), {seen['body']} humanoid pixels (need > 200); session "
            f"instruction {state.instruction!r}, waypoints {state.waypoints}") from None


def test_landing_page_and_ws_client_stream(served, page: Browser) -> None:
    settings, runtime = served
    base = f"http://{settings.host}:{settings.api_port}"
    page.navigate(base + "/")
    page.wait_for("document.getElementById('status').textContent.startsWith('Server ready')")
    assert page.evaluate("document.getElementById('scene-link').href").endswith(
        f":{settings.viser_port}/")
    page.navigate(base + "/ws.html")
    page.wait_for("typeof frames !== 'undefined' && frames >= 30", TIMEOUT_S)
    (live,) = wait_until(lambda: runtime.sessions.live("websocket"), "the page's session")
    page.evaluate("document.getElementById('instruction').value = 'a person jumps';"
                  "document.getElementById('instruct-form').requestSubmit()")
    wait_until(lambda: live.session.instruction == "a person jumps", "the ws.html instruction")
