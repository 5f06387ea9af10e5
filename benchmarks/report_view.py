"""Open a run's report.html in headless Chromium, take screenshots, check that the 3D viewer draws.

    python -m benchmarks.report_view demo_out/run [--out report_shots] [--chromium /usr/bin/chromium]

Needs Debian's ``chromium`` (``apt-get install chromium``); talks to it over the DevTools
protocol with ``websockets`` (installed with Prefect). Writes into ``--out``:
``page.png`` (the whole page), ``top.png`` (the first screen), ``viewer_scene.png`` and
``viewer_vehicle.png`` (the 3D viewer showing the scene, then the first vehicle), and prints
what it checked: every image loaded, no request left the machine, no JavaScript error, and
the viewer's WebGL canvas holds non-blank pixels (the viewer's own screenshot has points of
the measured green and generated orange). Exit 1 if a check fails.
"""

from __future__ import annotations

import argparse
import base64
import json
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--hide-scrollbars", "--window-size=1400,1000"]


class Tab:
    """One page over the DevTools protocol (requests answered in order; events kept)."""

    def __init__(self, ws_url: str):
        from websockets.sync.client import connect

        self.ws = connect(ws_url, max_size=None, open_timeout=30)
        self.n = 0
        self.events: list[dict] = []

    def call(self, method: str, timeout: float = 60, **params) -> dict:
        self.n += 1
        self.ws.send(json.dumps({"id": self.n, "method": method, "params": params}))
        end = time.time() + timeout
        while time.time() < end:
            msg = json.loads(self.ws.recv(timeout=max(end - time.time(), 0.1)))
            if msg.get("id") == self.n:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)
        raise TimeoutError(method)

    def wait_event(self, name: str, timeout: float = 60) -> dict:
        end = time.time() + timeout
        while time.time() < end:
            for i, e in enumerate(self.events):
                if e.get("method") == name:
                    return self.events.pop(i)
            try:
                self.events.append(json.loads(self.ws.recv(timeout=0.5)))
            except TimeoutError:
                pass
        raise TimeoutError(name)

    def js(self, expr: str):
        r = self.call("Runtime.evaluate", expression=expr, returnByValue=True, awaitPromise=True)
        return r.get("result", {}).get("value")

    def shot(self, path: Path, clip: dict | None = None) -> np.ndarray:
        params = {"format": "png", "captureBeyondViewport": True}
        if clip:
            params["clip"] = {**clip, "scale": 1}
        data = base64.b64decode(self.call("Page.captureScreenshot", timeout=120, **params)["data"])
        path.write_bytes(data)
        return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _coloured(img: np.ndarray, rgb, tol: int = 60) -> int:
    return int((np.abs(img.astype(int) - np.asarray(rgb)).max(axis=2) < tol).sum())


def _wait_viewer(tab: Tab, title: str, timeout: float = 60) -> bool:
    end = time.time() + timeout
    while time.time() < end:
        if tab.js(f"!!document.querySelector('#viewer .gtitle') && "
                  f"document.querySelector('#viewer .gtitle').textContent.startsWith({json.dumps(title)}) && "
                  "document.querySelectorAll('#viewer canvas').length > 0"):
            time.sleep(2.0)  # WebGL draws on the next frames
            return True
        time.sleep(0.5)
    return False


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="run directory (holds report.html)")
    ap.add_argument("--out", type=Path, default=Path("report_shots"))
    ap.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    a = ap.parse_args(argv)
    page = (a.run / "report.html").resolve()
    if not page.is_file():
        sys.exit(f"{page}: no report.html")
    a.out.mkdir(parents=True, exist_ok=True)
    profile = Path(tempfile.mkdtemp(prefix="zvec-chromium-"))
    proc = subprocess.Popen([a.chromium, *FLAGS, f"--user-data-dir={profile}", "--remote-debugging-port=0",
                             "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    failures = []
    try:
        port_file = profile / "DevToolsActivePort"
        for _ in range(200):
            if port_file.is_file() and port_file.read_text().strip():
                break
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10).read())
        tab = Tab(next(t for t in targets if t["type"] == "page")["webSocketDebuggerUrl"])
        for domain in ("Page", "Runtime", "Network", "Log"):
            tab.call(f"{domain}.enable")
        t0 = time.time()
        tab.call("Page.navigate", url=page.as_uri())
        tab.wait_event("Page.loadEventFired", timeout=120)
        print(f"loaded {page} in {time.time() - t0:.1f} s")

        requests = [e["params"]["request"]["url"] for e in tab.events if e.get("method") == "Network.requestWillBeSent"]
        remote = [u for u in requests if not u.startswith(("file:", "data:", "about:"))]
        print(f"requests: {len(requests)}, to a network: {len(remote)}")
        if remote:
            failures.append(f"requests left the machine: {remote[:3]}")
        # the vehicle figures load lazily (when scrolled to): load them all now
        tab.js("Array.from(document.images).forEach(i => { i.loading = 'eager'; })")
        for _ in range(120):
            if tab.js("Array.from(document.images).every(i => i.complete)"):
                break
            time.sleep(0.5)
        broken = tab.js("Array.from(document.images).filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.src)")
        print(f"images: {tab.js('document.images.length')}, not loaded: {len(broken)}")
        if broken:
            failures.append(f"images not loaded: {broken[:3]}")
        errors = [e for e in tab.events if e.get("method") == "Runtime.exceptionThrown"]
        if errors:
            failures.append(f"JavaScript errors: {[e['params']['exceptionDetails'].get('text') for e in errors][:3]}")

        has_viewer = tab.js("!!document.getElementById('viewer')")
        if has_viewer:
            for label, name in (("scene", None), ("vehicle", "vehicle_")):
                if name:
                    first = tab.js("Array.from(document.querySelectorAll('#viewer-pick option'))"
                                   ".map(o => o.value).find(v => v.startsWith('vehicle_')) || ''")
                    if not first:
                        continue
                    tab.js(f"zvecSelect({json.dumps(first)})")
                    title = first.replace("_", " ")
                else:
                    title = "scene"  # drawn when the viewer comes into sight
                    tab.js("document.getElementById('viewer').scrollIntoView()")
                drawn = _wait_viewer(tab, title)
                rect = tab.js("(() => { const r = document.getElementById('viewer').getBoundingClientRect();"
                              " return {x: r.left + window.scrollX, y: r.top + window.scrollY, width: r.width, height: r.height}; })()")
                img = tab.shot(a.out / f"viewer_{label}.png", rect)
                canvas_px = tab.js("Array.from(document.querySelectorAll('#viewer canvas')).map(c => c.width * c.height).reduce((a, b) => a + b, 0)")
                green, orange = _coloured(img, (20, 150, 60)), _coloured(img, (215, 85, 0), 80)
                print(f"viewer {label}: drawn {drawn}, canvas pixels {canvas_px:,}, green pixels {green:,}, "
                      f"orange pixels {orange:,}")
                if not drawn or green < 200:
                    failures.append(f"the 3D viewer did not draw the {label} (green pixels {green})")
        else:
            print("no 3D viewer in this report")

        tab.call("Emulation.setDeviceMetricsOverride", width=1400, height=1000, deviceScaleFactor=1, mobile=False)
        tab.js("window.scrollTo(0, 0)")
        tab.shot(a.out / "top.png", {"x": 0, "y": 0, "width": 1400, "height": 1000})
        size = tab.call("Page.getLayoutMetrics")["cssContentSize"]
        tab.shot(a.out / "page.png", {"x": 0, "y": 0, "width": 1400, "height": min(int(size["height"]), 30000)})
        print(f"page {int(size['width'])} × {int(size['height'])} px; screenshots in {a.out}/")
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        shutil.rmtree(profile, ignore_errors=True)
    for f in failures:
        print("FAIL:", f)
    print("ok" if not failures else f"{len(failures)} check(s) failed")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
