"""The harness of the pedal tests (tests/test_gui_pedal.py): the real `dexwild gui` process (which
starts its recorder process) on Xvfb with Qt's xcb platform, keys sent by xdotool (XTEST) as a USB
clicker or foot pedal sends them, the recorder's state read from its control socket (`status`,
`tracking`, never driven through it), the window read from the screen (`import -window root`) and
its questions by their X window titles, and what the screenshots show found by colour (ui/style.py).
The `start_gui` fixture is registered in tests/conftest.py."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np
import pytest

from app.config import load_rig_config
from contract import quality
from devices.sim import SimWorld
from recorder.control import ControlError, send_command
from tests.conftest import CONFIGS, REPO
from tests.helpers import start_xvfb
from ui import style

SCREEN = (800, 480)
DOCS = REPO / "docs" / "collector"
# The screenshots the tests take, each one shown in docs/COLLECTOR.md as collector/<name>.png.
SHOTS = ("ready", "recording", "verdict", "delete-question", "deleted", "tracking-view", "close-question", "upload")
DOC_IMAGE_BYTES = 80_000  # each, so that the page loads on a rig's slow link
WAIT_S = 30.0  # generous: a loaded 2-core machine; conditions are waited for, never timed
GOOD_S = 2.3  # each episode's length: past the server's least duration (2.0 s)
DEBOUNCE_S = 0.35  # between presses of one key: past the rig's 300 ms debounce, a new press
RED_TEXT_PX = 300  # red text drawn on the screen: the card's verdict (two bold lines) is several times that
COLLECTOR_LIST = (60, 32)  # where the collector list is drawn: the session row's first box, top left
# X window names (regular expressions): ui/main_window.py, ui/questions.py, ui/tracking_view.py
TITLE = "^DexWild recorder: "
DELETE_TITLE = "^Delete last episode$"
CLOSE_TITLE = "^Recording$"
VIEW_TITLE = "^Tracking camera$"


def rig_text() -> str:
    """The simulated single-hand rig recording into `d`: the cube never behind an occluder, but out
    of the camera's view now and then for 2-3.5 s (in view for 6 s and more in between); the
    cameras at 15 Hz and the glove at 60 Hz: less CPU, so that a loaded machine starves no
    stream into a dropout the verdict would reject (the tracking check samples at 8 Hz anyway)."""
    text = (CONFIGS / "sim-single.yaml").read_text()
    for old, new in (("data_root: ../data/sim-single", "data_root: d"), ("seed: 0", "seed: 1"),
                     ("occlusion_share: 0.08", "occlusion_share: 0.0"),
                     ("out_of_view_share: 0.03", "out_of_view_share: 0.15"), ("fps: 60", "fps: 15"),
                     ("fps: 120", "fps: 60")):
        assert old in text, old
        text = text.replace(old, new)
    return text


def first_out_of_view(config: Path, side: str = "right") -> float:
    """The scene time (s) at which the cube first leaves the tracking camera's view."""
    world = SimWorld(load_rig_config(config).simulation, [side])
    t = 0.0
    while world.in_view(side, t):
        t += 0.01
        assert t < 60, "the simulated cube never leaves the view"
    return t


# ---- the screen --------------------------------------------------------------------------------

def colour(hex_colour: str) -> np.ndarray:
    """A '#rrggbb' colour as OpenCV's BGR."""
    h = hex_colour.lstrip("#")
    return np.array([int(h[4:6], 16), int(h[2:4], 16), int(h[0:2], 16)])


def mask(img: np.ndarray, hex_colour: str, tol: int = 12) -> np.ndarray:
    return np.all(np.abs(img.astype(int) - colour(hex_colour)) <= tol, axis=2)


def filled(img: np.ndarray, hex_colour: str, min_area: int = 1500) -> list[tuple[int, int, int, int]]:
    """Boxes (x, y, w, h) of the areas filled with `hex_colour` (buttons, badges), largest first."""
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask(img, hex_colour, 2).astype(np.uint8))
    boxes = [tuple(int(v) for v in stats[i, :4]) for i in range(1, n) if stats[i, 4] >= min_area]
    return sorted(boxes, key=lambda b: -b[2] * b[3])


def text_pixels(img: np.ndarray, hex_colour: str) -> int:
    """How many pixels are drawn as text in `hex_colour`: thin strokes, not filled areas (a filled
    area survives an opening with a 7x7 square, a glyph's stroke does not)."""
    near = mask(img, hex_colour, 40).astype(np.uint8)
    solid = cv2.dilate(cv2.morphologyEx(near, cv2.MORPH_OPEN, np.ones((7, 7), np.uint8)), np.ones((5, 5), np.uint8))
    return int((near & (1 - solid)).sum())


def recording(img: np.ndarray) -> bool:
    """The red REC bar is on the screen."""
    return bool(filled(img, style.REC))


def idle(img: np.ndarray) -> bool:
    """The grey READY bar is on the screen (and no REC bar)."""
    return bool(filled(img, style.IDLE)) and not recording(img)


def colours(img: np.ndarray) -> int:
    """How many colours the screen shows (a camera picture has thousands, the window alone hundreds)."""
    return len(np.unique(img.reshape(-1, 3), axis=0))


def centre(box: tuple[int, int, int, int]) -> tuple[int, int]:
    x, y, w, h = box
    return x + w // 2, y + h // 2


@dataclass
class Rig:
    """The gui process on its Xvfb display; `shots`: the screenshots taken, by name."""

    display: str
    env: dict[str, str]
    data: Path
    proc: subprocess.Popen
    folder: Path
    shots: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def sock(self) -> Path:
        return self.data / "control.sock"

    def status(self) -> dict:
        return send_command(self.sock, "status")["status"]

    def seen(self, side: str = "right") -> bool:
        """Whether the recorder's live check sees the cube on the newest frame it analysed."""
        return bool(send_command(self.sock, "tracking")["result"]["seen"][side])

    def xdotool(self, *args: str) -> str:
        return subprocess.run(["xdotool", *args], check=True, env=self.env, capture_output=True, text=True,
                              timeout=30).stdout

    def windows(self, title: str) -> list[int]:
        """The visible X windows whose name matches `title`."""
        out = subprocess.run(["xdotool", "search", "--onlyvisible", "--name", title], env=self.env,
                             capture_output=True, text=True, timeout=30).stdout
        return [int(w) for w in out.split()]

    def pedal(self, *keys: str) -> None:
        """Pedal presses (X key names: Next is Page Down, Prior is Page Up; `sleep 0.35 key` between)."""
        self.xdotool("key", *keys)

    def click(self, at: tuple[int, int]) -> None:
        """A tap: the pointer moves there first (and the window sees it arrive), then clicks."""
        self.xdotool("mousemove", "--sync", str(at[0]), str(at[1]))
        time.sleep(0.2)  # a click sent with the move was once lost in eight runs: let the window see it first
        self.xdotool("click", "1")

    def wait(self, predicate: Callable[[], bool], what: str, timeout: float = WAIT_S) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            assert self.proc.poll() is None, f"the gui ended: {self.proc.stdout.read()}"
            if time.monotonic() > deadline:
                self.screen()  # left in the test's folder as screen.png, to see what it showed instead
                pytest.fail(f"not within {timeout:g} s: {what} (the screen: {self.folder / 'screen.png'})")
            time.sleep(0.05)

    def screen(self) -> np.ndarray:
        path = self.folder / "screen.png"
        subprocess.run(["import", "-window", "root", str(path)], check=True, env=self.env, timeout=30)
        img = cv2.imread(str(path))
        assert img is not None and img.shape[:2] == SCREEN[::-1], "import wrote no picture of the screen"
        return img

    def shot(self, name: str, shows: Callable[[np.ndarray], bool] = lambda img: True,
             what: str = "") -> np.ndarray:
        """Photograph the screen once it `shows` what the state must (the window redraws at 10 Hz).
        `name`: one of SHOTS (kept for the docs), or "check-..." (only checked)."""
        img: list[np.ndarray] = []

        def taken() -> bool:
            img[:] = [self.screen()]
            return shows(img[0])

        assert name in SHOTS or name.startswith("check-"), f"{name}: add it to SHOTS and docs/COLLECTOR.md"
        self.wait(taken, f"the screen to show {what or name}")
        self.shots[name] = img[0]
        cv2.imwrite(str(self.folder / f"{name}.png"), img[0])  # beside the test's files, to look at
        return img[0]

    def close_window(self, window: int) -> None:
        """Ask the window to close as a window manager's close button does: a WM_DELETE_WINDOW
        message (bare Xvfb has no window manager; `xdotool windowclose` would destroy the window)."""
        from Xlib import X, display, protocol

        d = display.Display(self.display)
        try:
            w = d.create_resource_object("window", window)
            protocols, delete = d.intern_atom("WM_PROTOCOLS"), d.intern_atom("WM_DELETE_WINDOW")
            w.send_event(protocol.event.ClientMessage(window=w, client_type=protocols,
                                                      data=(32, [delete, X.CurrentTime, 0, 0, 0])))
            d.flush()
        finally:
            d.close()


def viewable(rig: Rig, names: bool = False) -> list:
    """The X windows on the screen now (a dropdown's list is one of its own): their ids, or their
    names (what a failed wait had in front of it)."""
    from Xlib import X, display

    d = display.Display(rig.display)
    try:
        shown = [w for w in d.screen().root.query_tree().children if w.get_attributes().map_state == X.IsViewable]
        return [str(w.get_wm_name() or f"0x{w.id:x}") for w in shown] if names else [w.id for w in shown]
    finally:
        d.close()


@pytest.fixture
def start_gui(tmp_path) -> Iterator[Callable[[str], Rig]]:
    """Starts `dexwild gui` on the rig of rig_text() plus `extra` (a config section), on an Xvfb
    screen of the rig's size; at the end its recorder is told to stop and quit, and the screen ends."""
    for tool in ("Xvfb", "xdotool", "import", "convert"):
        assert shutil.which(tool), f"{tool} is required (installed by tools/system-deps.sh)"
    xvfb, display = start_xvfb(":84", f"{SCREEN[0]}x{SCREEN[1]}x24")
    env = os.environ | {"DISPLAY": display, "QT_QPA_PLATFORM": "xcb", "PYTHONUNBUFFERED": "1"}
    started: list[Rig] = []

    def start(extra: str = "") -> Rig:
        config = tmp_path / "rig.yaml"
        config.write_text(rig_text() + extra)
        proc = subprocess.Popen([sys.executable, "-m", "app", "gui", "--config", str(config)], cwd=REPO, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        started.append(Rig(display, env, tmp_path / "d", proc, tmp_path))
        return started[-1]

    try:
        yield start
    finally:
        for r in started:
            r.proc.kill()
            r.proc.wait(10)
            for cmd in ("stop", "quit"):  # the recorder outlives its window: one left recording must end too
                try:
                    send_command(r.sock, cmd, 5.0, retry_s=1.0)
                except ControlError:
                    pass
        xvfb.terminate()
        xvfb.wait(5)


def ready(rig: Rig) -> int:
    """Wait for the window and every sensor; give the window the keyboard (as the only window on
    the rig's screen has it); its X window id."""
    def answers() -> bool:
        try:
            return all(d["state"] == "ok" for d in rig.status()["devices"])
        except ControlError:
            return False

    rig.wait(answers, "the recorder answering with every sensor OK")
    rig.wait(lambda: bool(rig.windows(TITLE)), "the window on the screen")
    (window,) = rig.windows(TITLE)
    rig.xdotool("windowfocus", "--sync", str(window))
    return window


def state(rig: Rig, state: str) -> None:
    rig.wait(lambda: rig.status()["state"] == state, f"the recorder {state}")


def record(rig: Rig, seconds: float = GOOD_S, meanwhile: Callable[[], object] = lambda: None) -> dict:
    """One episode by the pedal: Page Down, `seconds` of recording (`meanwhile` is called once it
    records), Page Down; its summary."""
    before = rig.status()["count_at_location"]
    rig.pedal("Next")
    state(rig, "recording")
    meanwhile()
    rig.wait(lambda: rig.status()["elapsed_s"] >= seconds, f"{seconds} s of recording")
    rig.pedal("Next")
    rig.wait(lambda: rig.status()["state"] == "idle" and rig.status()["count_at_location"] == before + 1,
             "the episode stopped and saved")
    return rig.status()["last_episode"]


def verdict(summary: dict) -> quality.Verdict:
    return quality.Verdict.from_dict(summary["verdict"])


def save_docs(names: list[str], folder: Path) -> None:
    """Into docs/collector/ as 8-bit palette PNGs (ImageMagick, which `import` comes with): the
    camera pictures' noise would make full-colour ones 100 KB and more each."""
    DOCS.mkdir(exist_ok=True)
    for name in (n for n in names if n in SHOTS):
        full = folder / f"{name}.png"
        subprocess.run(["convert", str(full), "-dither", "None", "-colors", "64", f"png8:{DOCS / full.name}"],
                       check=True, timeout=60)
