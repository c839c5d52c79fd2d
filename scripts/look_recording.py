#!/usr/bin/env python3
"""Look at a formation.rrd as a user would: in the Rerun web viewer of the installed
rerun-sdk, in headless Chromium, one screenshot per tab of the time-series views (the
map beside them in each). A developer tool, not a test: nothing here is asserted.

    python scripts/look_recording.py runs/paper-line/formation.rrd /tmp/shots
    python scripts/look_recording.py FILE DIR --scheme light --size 1920x1080

Needs Chromium and Playwright (`apt-get install -y chromium`, `pip install -e '.[look]'`);
Playwright drives the system's Chromium (its own browser download is not needed). The
viewer (`rerun --serve-web`) binds 127.0.0.1 only, on free ports, and is stopped at the
end. Writes DIR/tab1.png ... DIR/tabN.png (tab k active, in the tab bar's order; tab1 as
the file opens) and prints each path. The tabs are found in the pixels of the tab bar,
right of the line between the map and the tabs: clusters of text separated by gaps of
`_TAB_GAP_PX` or more (tabs behind the bar's overflow arrow, in a narrow window, are
not reached).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vehicle_sim.output.rerun_cli import rerun_executable
from vehicle_sim.output.viewer import VIEWER_HOST, listening

if TYPE_CHECKING:
    from playwright.sync_api import Page

CHROMIUM = Path("/usr/bin/chromium")  # Debian's package
INSTALL = "apt-get install -y chromium chromium-driver; pip install -e '.[look]'"
_GL_FLAGS = ["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
_TAB_BAR_Y = (40, 60)  # the row of view titles and tabs, in CSS pixels from the top
_TAB_GAP_PX = 12  # wider than a word space or the icon-to-title gap, narrower than between tabs
_MIN_TAB_PX = 20  # a tab's icon and title are wider; the overflow arrow is narrower
_INK = 40  # a pixel this much brighter or darker than the bar's background is text or icon
# the time panel's play bar, in CSS pixels from the bottom: drawn once data has come (the
# blueprint, sent when the file opens, lays out empty views before that)
_TIME_BAR_FROM_BOTTOM = (30, 10)
_BAR_STD = 10.0  # grey levels varying less in that band: no play bar yet


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind((VIEWER_HOST, 0))
        return int(sock.getsockname()[1])


@contextlib.contextmanager
def _web_viewer(rrd: Path, timeout_s: float) -> Iterator[str]:
    """Serve `rrd` in the web viewer on 127.0.0.1; yields the page's URL. The `rerun`
    wrapper starts the real binary as a child: its process group is stopped at the end."""
    exe = rerun_executable()
    if exe is None:
        raise SystemExit("look_recording: no `rerun` executable (it comes with rerun-sdk)")
    web, grpc = _free_port(), _free_port()
    proc = subprocess.Popen(
        [exe, "--serve-web", "--bind", VIEWER_HOST, "--web-viewer-port", str(web),
         "--port", str(grpc), "--renderer", "webgl", str(rrd)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + timeout_s
        while not (listening(web) and listening(grpc)):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"look_recording: the web viewer did not start ({proc.poll()})")
            time.sleep(0.1)
        source = f"rerun%2Bhttp%3A%2F%2F{VIEWER_HOST}%3A{grpc}%2Fproxy"
        yield f"http://{VIEWER_HOST}:{web}/?url={source}&renderer=webgl"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        proc.wait()


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image  # matplotlib's dependency

    return np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.int16)


def _settle(page: Page, width: int, timeout_s: float) -> bytes:
    """A screenshot once two in a row, 1 s apart, equal the one before them (the software
    renderer takes seconds per frame, and data streams in) and the time panel's play bar
    is drawn (empty views wait for the data); the pointer moves a pixel each time so
    that the viewer repaints."""
    shots: list[bytes] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        page.mouse.move(width // 2 + len(shots) % 2, 2)
        time.sleep(1.0)
        shots.append(page.screenshot())
        stable = len(shots) >= 3 and shots[-1] == shots[-2] == shots[-3]
        top, bottom = _TIME_BAR_FROM_BOTTOM
        if stable and _pixels(shots[-1])[-top:-bottom].std() > _BAR_STD:
            return shots[-1]
    raise SystemExit(f"look_recording: the viewer did not settle in {timeout_s:g} s")


def _divider(pixels: np.ndarray) -> int:
    """x of the line between the map and the tabs: the column nearest the middle that is
    one colour, unlike the background, from below the title bars to above the time panel."""
    main = pixels[100:-150]
    background = np.median(main)
    flat = (main.std(axis=0) == 0) & (np.abs(main[0] - background) > 10)
    columns = np.flatnonzero(flat)
    if len(columns) == 0:
        raise SystemExit("look_recording: no divider between the map and the tabs")
    return int(columns[np.argmin(np.abs(columns - pixels.shape[1] / 2))])


def _tab_centres(png: bytes) -> list[float]:
    """x of each tab title's centre, left to right: the clusters of ink in the tab bar's
    row right of the divider, wider than the overflow arrow."""
    pixels = _pixels(png)
    row = pixels[_TAB_BAR_Y[0] : _TAB_BAR_Y[1]]
    ink = np.flatnonzero((np.abs(row - np.median(row)) > _INK).any(axis=0))
    ink = ink[ink > _divider(pixels)]
    if len(ink) == 0:
        return []
    breaks = np.flatnonzero(np.diff(ink) >= _TAB_GAP_PX)
    starts = np.concatenate(([ink[0]], ink[breaks + 1]))
    ends = np.concatenate((ink[breaks], [ink[-1]]))
    return [(s + e) / 2 for s, e in zip(starts, ends, strict=True) if e - s > _MIN_TAB_PX]


def look(rrd: Path, out: Path, size: tuple[int, int], scheme: str, timeout_s: float) -> int:
    """Screenshot every tab of `rrd` into `out`; 0, or 1 if no tab was found."""
    from playwright.sync_api import sync_playwright

    out.mkdir(parents=True, exist_ok=True)
    width, height = size
    with _web_viewer(rrd, timeout_s) as url, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=_GL_FLAGS)
        page = browser.new_page(viewport={"width": width, "height": height}, color_scheme=scheme)
        page.goto(url)
        shot = _settle(page, width, timeout_s)
        centres = _tab_centres(shot)
        for k, x in enumerate(centres, start=1):
            if k > 1:
                page.mouse.click(x, sum(_TAB_BAR_Y) / 2)
                shot = _settle(page, width, timeout_s)
            path = out / f"tab{k}.png"
            path.write_bytes(shot)
            print(path)
        browser.close()
    if not centres:
        print("look_recording: no tabs found in the tab bar", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rrd", type=Path, help="the recording (.rrd)")
    parser.add_argument("out", type=Path, help="directory for the PNGs")
    parser.add_argument("--size", default="1600x1000", help="viewport WxH in CSS pixels")
    parser.add_argument("--scheme", choices=("dark", "light"), default="dark")
    parser.add_argument("--timeout", type=float, default=120.0, help="s per wait (120)")
    args = parser.parse_args(argv)
    if not CHROMIUM.exists():
        print(f"look_recording: no Chromium at {CHROMIUM}: {INSTALL}", file=sys.stderr)
        return 2
    if importlib.util.find_spec("playwright") is None:
        print(f"look_recording: playwright is not installed: {INSTALL}", file=sys.stderr)
        return 2
    if not args.rrd.is_file():
        print(f"look_recording: no file {args.rrd}", file=sys.stderr)
        return 2
    width, _, height = args.size.partition("x")
    return look(args.rrd, args.out, (int(width), int(height)), args.scheme, args.timeout)


if __name__ == "__main__":
    sys.exit(main())
