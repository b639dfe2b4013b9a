"""report.html at ShapeNet scale: render time, file size and headless-Chromium load time.

    .venv/bin/python bench/report_scale.py N [N ...] [--out DIR] [--previews 24] [--runs 3]
                                           [--screenshot PATH] [--no-browser]

Builds a synthetic status document of N records (`synthetic_status`: eight ShapeNet synsets
in ShapeNetCore's proportions, metrics drawn around what the toy/fast presets give, about 8%
low quality under the default gate F@h >= 0.9, 1% failed with a few reasons, 0.2% stale, and
some names holding `#`, `?`, `%`, `<`, `"` and a `</script>`), writes real preview.png files
for the first few records, renders OUT/report.html with tetrapipe.flows.report.write_report and prints
the render time and size. Then, if Chromium is installed (`chromium` on PATH, or $CHROMIUM),
it loads the file in headless Chromium through the DevTools protocol (a fresh tab per run):
prints the navigation timing (responseEnd, DOMContentLoaded, loadEventEnd, all from
navigationStart) per run, the time one column sort and one status filter take on the full
record set, and writes a screenshot of the top of the page (1400 px wide).

The generator is also what tests/test_report_scale.py uses (imported from this file).
"""
from __future__ import annotations

import argparse
import base64
import json
import os
import random
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from PIL import Image, ImageDraw
from websockets.sync.client import connect

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# after the path set-up, so the script runs from a checkout without an install
from tetrapipe.flows.report import write_report  # noqa: E402
from tetrapipe.pipeline import manifest as mf  # noqa: E402
from tetrapipe.pipeline.store import PREVIEW_NAME  # noqa: E402

#: ShapeNetCore v2 synsets and their model counts (the eight largest)
SYNSETS = {"04379243": 8436, "03001627": 6778, "02691156": 4045, "02958343": 3514,
           "04256520": 3173, "04090263": 2373, "03636649": 2318, "04530566": 1939}
#: failure reasons and their relative frequency among the failed
FAIL_REASONS = {"unreadable": 5, "degenerate": 3, "too_large": 2, "timeout": 2, "diverged": 1}
#: names that must survive the page as text: percent-quoted in URLs, escaped in HTML and JSON
CRAFTED = ("a#b?c%d", 'say "hi"', "100%25 done", "q?x=1&y=2", "it's <b>bold</b>",
           "</script><script>alert(1)</script>", "javascript:x", "<!--x", "\u00e9t\u00e9 \u2028")


def _record(rng: random.Random, synset: str, model_id: str, split: str, r: float) -> dict:
    base = {"synset": synset, "model_id": model_id, "split": split, "warnings": [],
            "metrics": {}, "fit_seconds": None, "computed_at": None, "low_quality": False,
            "quality_issues": [], "reason": None, "message": None, "transient": False,
            "record_key": None, "source": f"/data/ShapeNetCore.v2/{synset}/{model_id}/models/model_normalized.obj"}
    if r < 0.01:                                       # failed
        reason = rng.choices(list(FAIL_REASONS), weights=list(FAIL_REASONS.values()))[0]
        msg = {"unreadable": "{src}: unreadable (line 1234: expected 3 vertex indices)",
               "degenerate": "{src}: degenerate (every face has zero area)",
               "too_large": "{src}: too_large (2,104,330 faces > max_faces 1,000,000)",
               "timeout": "shape task exceeded 900 s (worker killed)\nretried once",
               "diverged": "fit produced NaN after 2 retries\nTraceback (most recent call last): ..."}[reason]
        base.update(status="failed", reason=reason, message=msg.format(src=base["source"]),
                    transient=reason == "timeout")
        return base
    if r < 0.0105:                                     # a model folder without a mesh
        base.update(status="skipped", reason="missing_mesh",
                    message=f"/data/ShapeNetCore.v2/{synset}/{model_id}: model folder has no mesh file")
        return base
    f = min(1.0, max(0.0, rng.betavariate(25, 1.0)))
    m = {"fscore_h": f, "fscore_half_h": max(0.0, f - abs(rng.gauss(0.12, 0.05))),
         "chamfer_l1": rng.lognormvariate(-4.6, 0.45), "normal_consistency": min(1.0, rng.gauss(0.9, 0.04)),
         "silhouette_iou": min(1.0, rng.gauss(0.95, 0.02)), "depth_l1": rng.lognormvariate(-4.4, 0.5),
         "color_psnr": rng.gauss(24.5, 3.0), "oracle": {"fscore_h": min(1.0, rng.gauss(0.985, 0.01))}}
    base.update(metrics=m, fit_seconds=rng.lognormvariate(3.3, 0.3),
                computed_at=f"2025-06-{1 + int(r * 1000) % 28:02d}T{int(r * 1e5) % 24:02d}:"
                            f"{int(r * 1e7) % 60:02d}:{int(r * 1e9) % 60:02d}+00:00",
                record_key="k" + "%015x" % rng.getrandbits(60))
    if r < 0.012:                                      # stale: config changed since
        base.update(status="stale", reason="stale", message="config_hash differs")
    else:
        base["status"] = "done"
        if f < 0.9:
            base.update(low_quality=True, quality_issues=[f"fscore_h {f:.4g} < 0.9"])
    return base


def synthetic_status(n: int, seed: int = 0) -> tuple[dict, dict]:
    """(status document, build info) of n synthetic records, shaped like
    tetrapipe.pipeline.manifest.summarize() and build.json."""
    rng = random.Random(seed)
    names = list(SYNSETS)
    weights = list(SYNSETS.values())
    shapes = []
    for i in range(n):
        synset = rng.choices(names, weights=weights)[0]
        model_id = "%032x" % rng.getrandbits(128)
        if i % 97 == 5:                                # about 1% crafted names
            model_id = f"{CRAFTED[(i // 97) % len(CRAFTED)]} {i}"
        split = rng.choices(("train", "val", "test"), weights=(8, 1, 1))[0]
        shapes.append(_record(rng, synset, model_id, split, rng.random()))
    status = {s: sum(st["status"] == s for st in shapes) for s in ("done", "failed", "stale", "pending")}
    status["low_quality"] = sum(st["low_quality"] for st in shapes)
    status["skipped_no_mesh"] = sum(st["status"] == "skipped" for st in shapes)
    status["shapes"] = shapes
    summary = {**{k: status[k] for k in ("done", "failed", "stale", "pending", "low_quality")},
               "shapes": n, "fitted": status["done"], "skipped": 0, "rescored": 0,
               "failed_now": status["failed"], "seconds": 41.0 * n / 16}
    info = {"source": "/data/ShapeNetCore.v2", "preset": "fast", "resolution": 128,
            "grid_hash": "9f3c2a" * 6, "config_hash": "c0ffee" * 2 + "abcd",
            "quality": {"minimum": {"fscore_h": 0.9}, "maximum": {}}, "summary": summary}
    return status, info


def write_previews(out: Path, status: dict, count: int) -> int:
    """Real preview.png files (a 4x2 grid of coloured tiles, 512x256) for the first `count`
    done records; returns how many were written."""
    written = 0
    for i, st in enumerate(s for s in status["shapes"] if s["status"] == "done"):
        if written >= count:
            break
        img = Image.new("RGB", (512, 256), (246, 247, 249))
        d = ImageDraw.Draw(img)
        for row in range(2):
            for col in range(4):
                hue = (i * 37 + col * 50 + row * 20) % 256
                d.ellipse((col * 128 + 24, row * 128 + 24, col * 128 + 104, row * 128 + 104),
                          fill=(hue, 255 - hue, 128 + row * 60))
        p = mf.record_folder(out, st["synset"], st["model_id"]) / PREVIEW_NAME
        p.parent.mkdir(parents=True, exist_ok=True)
        img.save(p)
        written += 1
    return written


# ---------------------------------------------------------------------------- Chromium
def chromium_path() -> str | None:
    """The Chromium binary ($CHROMIUM, or chromium / chromium-browser / google-chrome on PATH)."""
    for c in (os.environ.get("CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        if c and shutil.which(c):
            return shutil.which(c)
    return None


class Browser:
    """Headless Chromium driven over the DevTools protocol (websockets' sync client)."""

    def __init__(self, binary: str, width: int = 1400, height: int = 1000):
        self.profile = tempfile.mkdtemp(prefix="report-chromium-")
        self.width, self.height = width, height
        self.proc = subprocess.Popen(
            [binary, "--headless=new", "--disable-gpu", "--no-sandbox", "--no-first-run",
             "--no-default-browser-check", "--disable-extensions", "--disable-background-networking",
             "--allow-file-access-from-files", f"--window-size={width},{height}",
             "--remote-debugging-port=0", f"--user-data-dir={self.profile}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = Path(self.profile) / "DevToolsActivePort"
        deadline = time.time() + 30
        while not (port_file.is_file() and port_file.read_text().strip()):
            if time.time() > deadline or self.proc.poll() is not None:
                self.close()
                raise RuntimeError("chromium did not open its DevTools port")
            time.sleep(0.05)
        self.port = int(port_file.read_text().split()[0])
        self._id = 0

    def _json(self, path: str, method: str = "GET"):
        req = urllib.request.Request(f"http://127.0.0.1:{self.port}{path}", method=method)
        with urllib.request.urlopen(req, timeout=10) as r:
            return json.loads(r.read())

    def load(self, url: str, screenshot: Path | None = None, interact: bool = False,
             timeout: float = 60, expressions: dict[str, str] | None = None) -> dict:
        """Open `url` in a fresh tab; returns its navigation timing (ms from navigationStart),
        the shape-table row count, the values of `expressions` (name -> JS expression,
        evaluated in order after the screenshot), optionally interaction timings, and writes
        a screenshot."""
        tab = self._json("/json/new?about:blank", method="PUT")
        try:
            with connect(tab["webSocketDebuggerUrl"], max_size=None, open_timeout=10) as ws:
                def call(method, **params):
                    self._id += 1
                    mid = self._id
                    ws.send(json.dumps({"id": mid, "method": method, "params": params}))
                    while True:
                        msg = json.loads(ws.recv(timeout=timeout))
                        if msg.get("id") == mid:
                            if "error" in msg:
                                raise RuntimeError(f"{method}: {msg['error']}")
                            return msg.get("result", {})
                        if msg.get("method") == "Page.loadEventFired":
                            self._loaded = True

                def evaluate(expr):
                    r = call("Runtime.evaluate", expression=expr, returnByValue=True)
                    if "exceptionDetails" in r:
                        raise RuntimeError(f"{expr}: {r['exceptionDetails']}")
                    return r["result"].get("value")

                call("Emulation.setDeviceMetricsOverride", width=self.width, height=self.height,
                     deviceScaleFactor=1, mobile=False)
                call("Page.enable")
                call("Runtime.enable")
                self._loaded = False
                t0 = time.perf_counter()
                call("Page.navigate", url=url)
                deadline = time.time() + timeout
                while not self._loaded:
                    msg = json.loads(ws.recv(timeout=max(0.1, deadline - time.time())))
                    if msg.get("method") == "Page.loadEventFired":
                        self._loaded = True
                    elif msg.get("method") == "Runtime.exceptionThrown":
                        raise RuntimeError(f"page script error: {msg['params']}")
                wall = (time.perf_counter() - t0) * 1000
                while True:      # loadEventEnd is set once the load handlers returned
                    t = evaluate("JSON.stringify(performance.timing)")
                    t = json.loads(t)
                    if t["loadEventEnd"]:
                        break
                    time.sleep(0.01)
                nav = t["navigationStart"]
                res = {k: t[k] - nav for k in ("responseEnd", "domInteractive",
                                              "domContentLoadedEventEnd", "loadEventEnd")}
                res["wall_navigate_to_load_ms"] = round(wall, 1)
                res["rows_rendered"] = evaluate("document.querySelectorAll('#shapes tbody tr').length")
                res["imgs_in_table"] = evaluate("document.querySelectorAll('#shapes img').length")
                res["pageinfo"] = evaluate("document.getElementById('pageinfo').textContent")
                if screenshot is not None:
                    height = min(int(evaluate("document.documentElement.scrollHeight")), 4000)
                    shot = call("Page.captureScreenshot", format="png", captureBeyondViewport=True,
                                clip={"x": 0, "y": 0, "width": self.width, "height": height, "scale": 1})
                    Path(screenshot).write_bytes(base64.b64decode(shot["data"]))
                    res["screenshot"] = str(screenshot)
                for name, expr in (expressions or {}).items():
                    res[name] = evaluate(expr)
                if interact:
                    res["sort_ms"] = evaluate(
                        "(function(){var t=performance.now();"
                        "document.querySelector('#shapes th[data-col=\"6\"]').click();"
                        "return performance.now()-t})()")
                    res["filter_ms"] = evaluate(
                        "(function(){var s=document.getElementById('stf'),t=performance.now();"
                        "s.value='failed';s.dispatchEvent(new Event('change'));"
                        "var d=performance.now()-t;s.value='';s.dispatchEvent(new Event('change'));"
                        "return d})()")
                    res["after_filter_reset"] = evaluate(
                        "document.getElementById('pageinfo').textContent")
                return res
        finally:
            try:
                self._json(f"/json/close/{tab['id']}")
            except Exception:
                pass

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        shutil.rmtree(self.profile, ignore_errors=True)


def run(n: int, out: Path, previews: int, runs: int, screenshot: Path | None,
        browser: Browser | None) -> dict:
    t = time.perf_counter()
    status, info = synthetic_status(n)
    gen_s = time.perf_counter() - t
    wrote = write_previews(out, status, previews)
    t = time.perf_counter()
    path = write_report(out, status, info)
    render_s = time.perf_counter() - t
    size = path.stat().st_size
    res = {"n": n, "generate_s": round(gen_s, 2), "render_s": round(render_s, 2),
           "bytes": size, "bytes_per_record": round(size / n, 1), "previews": wrote,
           "counts": {k: status[k] for k in ("done", "low_quality", "failed", "stale", "pending")}}
    print(f"N={n}: render {render_s:.2f} s, {size / 1e6:.2f} MB ({size / n:.0f} B/record), "
          f"{wrote} previews; counts {res['counts']}", flush=True)
    if browser is not None:
        loads = []
        for i in range(runs):
            r = browser.load(path.resolve().as_uri(), screenshot=screenshot if i == runs - 1 else None,
                             interact=i == runs - 1)
            loads.append(r)
            print(f"  chromium run {i + 1}: " + ", ".join(f"{k} {v}" for k, v in r.items()), flush=True)
        le = [r["loadEventEnd"] for r in loads]
        res.update(load_ms=le, load_ms_median=statistics.median(le),
                   sort_ms=round(loads[-1].get("sort_ms", 0), 1),
                   filter_ms=round(loads[-1].get("filter_ms", 0), 1))
        print(f"  loadEventEnd ms: {le} (median {statistics.median(le):.0f}); sort "
              f"{res['sort_ms']} ms, filter {res['filter_ms']} ms", flush=True)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("n", type=int, nargs="+")
    ap.add_argument("--out", help="parent folder (default: a temporary one, removed)")
    ap.add_argument("--previews", type=int, default=24, help="real preview.png files written")
    ap.add_argument("--runs", type=int, default=3, help="Chromium loads per N")
    ap.add_argument("--screenshot", default="/tmp/report_{n}.png", help="PATH ({n}: record count)")
    ap.add_argument("--no-browser", action="store_true")
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args(argv)
    binary = None if a.no_browser else chromium_path()
    if binary is None and not a.no_browser:
        print("chromium not found: render only (apt-get install -y chromium)")
    parent = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="report-scale-"))
    browser = Browser(binary) if binary else None
    results = []
    try:
        for n in a.n:
            out = parent / f"out_{n}"
            shutil.rmtree(out, ignore_errors=True)
            out.mkdir(parents=True)
            results.append(run(n, out, a.previews, a.runs,
                               Path(a.screenshot.format(n=n)) if browser else None, browser))
    finally:
        if browser is not None:
            browser.close()
        if not a.out:
            shutil.rmtree(parent, ignore_errors=True)
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
