"""report.html at scale (issue 12 item 5), on a few hundred synthetic records from
bench/report_scale.py: bounded HTML (no row per record), the embedded JSON holds every record,
the per-synset, histogram and failure sections agree with the status document, crafted names
cannot break out of the JSON script element or the links, and (when Chromium is installed)
the page renders in headless Chromium."""
from __future__ import annotations

import html.parser
import importlib.util
import json
import os
import re
import statistics
from collections import Counter
from pathlib import Path
from unittest import mock
from urllib.parse import unquote

import pytest

from tetrapipe.flows.artifacts import REPORT_URL_ENV, artifact_key
from tetrapipe.flows.report import (
    EXAMPLES,
    HIST_BINS,
    HIST_METRICS,
    PAGE_SIZE,
    ROW_FIELDS,
    ROW_STATUSES,
    SYNSET_METRICS,
    render_report,
    synset_summary,
    synset_table_markdown,
    write_report,
)
from tetrapipe.pipeline import manifest as mf

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("report_scale", ROOT / "bench" / "report_scale.py")
rs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rs)

N = 400
#: names that must stay text: put first, so they are also on the HTML's static first page
EVIL = ["</script><script>window.__pwned=1</script>", "javascript:x", "a#b?c%d",
        "<!--", "it's \"quoted\" & <b>bold</b>", "x\u2028y"]


class _Page(html.parser.HTMLParser):
    """Scripts, URLs, <tr> count, and the text of the tables' body cells by table id."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.scripts: list[tuple[dict, str]] = []
        self.urls: list[str] = []
        self.trs = 0
        self.tables: dict[str, list[list[str]]] = {}
        self.svgs: dict[str, list[str]] = {}      # histogram id -> the bars' <title> texts
        self._script = None
        self._table = []
        self._cell = None
        self._tbody = False
        self._hist = None
        self._title = None
        self._depth_div = 0

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.urls += [v for k, v in attrs if k in ("href", "src") and v is not None]
        if tag == "script":
            self._script = [a, ""]
        elif tag == "table":
            self._table.append(a.get("id"))
            self.tables.setdefault(a.get("id"), [])
        elif tag == "tbody":
            self._tbody = True
        elif tag == "tr":
            self.trs += 1
            if self._tbody and self._table:
                self.tables[self._table[-1]].append([])
        elif tag in ("td",) and self._tbody and self._table:
            self._cell = ""
        elif tag == "div" and (a.get("id") or "").startswith("hist-"):
            self._hist = a["id"][5:]
            self.svgs[self._hist] = []
        elif tag == "rect" and self._hist:
            self._title = "rect"
        elif tag == "title" and self._title == "rect":
            self._title = ""

    def handle_endtag(self, tag):
        if tag == "script" and self._script is not None:
            self.scripts.append(tuple(self._script))
            self._script = None
        elif tag == "table":
            self._table.pop()
        elif tag == "tbody":
            self._tbody = False
        elif tag == "td" and self._cell is not None:
            self.tables[self._table[-1]][-1].append(" ".join(self._cell.split()))
            self._cell = None
        elif tag == "title" and isinstance(self._title, str) and self._title != "rect":
            self.svgs[self._hist].append(self._title)
            self._title = None
        elif tag == "svg":
            self._hist = None

    def handle_data(self, data):
        if self._script is not None:
            self._script[1] += data
        if self._cell is not None:
            self._cell += data
        if isinstance(self._title, str) and self._title != "rect":
            self._title += data


def _doc(n: int, out: Path, previews: int = 8, evil: bool = True):
    status, info = rs.synthetic_status(n, seed=3)
    if evil:
        shapes = status["shapes"]
        donors = [st for st in shapes[20:] if st["status"] == "done"]
        for i, name in enumerate(EVIL):            # the first records: done, crafted names
            shapes[i] = {**donors[i], "model_id": name}
        shapes[len(EVIL)].update(status="failed", reason="unreadable", transient=False,
                                 model_id="<img src=x onerror=alert(1)>", metrics={},
                                 low_quality=False, quality_issues=[], fit_seconds=None,
                                 message="<script>alert(1)</script>\nsecond line")
        for s in ("done", "failed", "stale", "pending"):
            status[s] = sum(st["status"] == s for st in status["shapes"])
        status["low_quality"] = sum(st["status"] == "done" and st["low_quality"] for st in status["shapes"])
    out.mkdir(parents=True, exist_ok=True)
    rs.write_previews(out, status, previews)
    return status, info


def _parse(text: str) -> _Page:
    p = _Page()
    p.feed(text)
    p.close()
    return p


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "out"
    status, info = _doc(N, out)
    path = write_report(out, status, info)
    text = path.read_text(encoding="utf-8")
    return out, status, info, text, _parse(text)


def _data(p: _Page) -> dict:
    [(attrs, body)] = [s for s in p.scripts if s[0].get("id") == "shape-data"]
    assert attrs.get("type") == "application/json"
    return json.loads(body)


def test_html_is_bounded_not_one_row_per_record(tmp_path):
    out = tmp_path / "out"
    sizes = {}
    for n in (300, 900):
        status, info = _doc(n, out / str(n), previews=4, evil=False)
        text = render_report(out / str(n), status, info)
        p = _parse(text)
        sizes[n] = len(text.encode())
        assert len(p.tables["shapes"]) == PAGE_SIZE                # one page written, not n rows
        assert p.trs < PAGE_SIZE + 60, p.trs
    per_record = (sizes[900] - sizes[300]) / 600
    assert per_record <= 200, per_record


def test_embedded_json_holds_every_record(page):
    out, status, _, _, p = page
    d = _data(p)
    assert d["fields"] == list(ROW_FIELDS) and d["statuses"] == list(ROW_STATUSES)
    rows = d["rows"]
    assert len(rows) == len(status["shapes"]) == N
    f = {k: i for i, k in enumerate(d["fields"])}
    for st, r in zip(status["shapes"], rows):
        assert len(r) == len(ROW_FIELDS)
        assert (r[f["synset"]], r[f["model_id"]], r[f["split"]]) == (st["synset"], st["model_id"], st["split"])
        want = "low" if st["status"] == "done" and st["low_quality"] else st["status"]
        assert d["statuses"][r[f["status"]]] == want
        if st["status"] in ("done", "stale"):
            for k in ("fscore_h", "fscore_half_h", "chamfer_l1", "color_psnr", "normal_consistency"):
                assert r[f[k]] == pytest.approx(st["metrics"][k], rel=1e-3), k
            assert r[f["oracle_fscore_h"]] == pytest.approx(st["metrics"]["oracle"]["fscore_h"], rel=1e-3)
        else:
            assert r[f["fscore_h"]] is None
        if st["status"] == "failed":
            assert r[f["note"]].startswith(st["reason"] + ": ")
        pv = mf.record_folder(out, st["synset"], st["model_id"]) / "preview.png"
        if pv.is_file():
            assert r[f["preview"]].startswith("./")
            assert out / unquote(r[f["preview"]][2:]) == pv
        else:
            assert r[f["preview"]] is None
    assert sum(r[f["preview"]] is not None for r in rows) == 8


def test_per_synset_table_matches_the_status_document(page):
    _, status, _, _, p = page
    want = Counter()
    for st in status["shapes"]:
        want[st["synset"], st["status"]] += 1
        want[st["synset"], "shapes"] += 1
        want[st["synset"], "low"] += st["status"] == "done" and bool(st["low_quality"])
    rows = p.tables["synsets"]
    assert [r[0] for r in rows] == sorted({st["synset"] for st in status["shapes"]})
    cols = ("shapes", "done", "low", "failed", "stale", "pending", "skipped")
    for r in rows:
        assert [int(v) for v in r[1:8]] == [want[r[0], c] for c in cols], r
        done = [st["metrics"]["chamfer_l1"] for st in status["shapes"]
                if st["synset"] == r[0] and st["status"] == "done"]
        assert float(r[8]) == pytest.approx(statistics.median(done), abs=6e-5)   # median CD
    total = {c: sum(int(r[1 + i]) for r in rows) for i, c in enumerate(cols)}
    assert total == {"shapes": N, "done": status["done"], "low": status["low_quality"],
                     "failed": status["failed"], "stale": status["stale"], "pending": status["pending"],
                     "skipped": status["skipped_no_mesh"]}
    # the markdown artifact's table: same counts, one line per synset
    md = synset_table_markdown([mf.ShapeState(**st) for st in status["shapes"]])
    lines = md.splitlines()
    assert len(lines) == 2 + len(rows)
    for line, r in zip(lines[2:], rows):
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[0] == r[0] and cells[1:8] == r[1:8]
        assert len(cells) == 8 + len(SYNSET_METRICS)


def test_markdown_synset_table_escapes_names():
    sts = [mf.ShapeState(synset="s|x](javascript:1)", model_id="m", status="done", metrics={"fscore_h": 1.0}),
           mf.ShapeState(synset="<b>", model_id="m", status="failed", reason="unreadable")]
    md = synset_table_markdown(sts)
    for line in md.splitlines()[2:]:
        assert len(re.findall(r"(?<!\\)\|", line)) == 9 + len(SYNSET_METRICS), line
    assert "<b>" not in md and "](" not in md.replace("\\]\\(", "")
    assert synset_summary(sts)[1]["median"]["fscore_h"] == 1.0


def test_histograms_are_inline_svg_of_the_done_records(page):
    _, status, _, text, p = page
    assert set(p.svgs) == set(HIST_METRICS) >= {"chamfer_l1", "fscore_h", "color_psnr"}
    for k, titles in p.svgs.items():
        assert len(titles) == HIST_BINS
        counts = [int(t.rsplit(":", 1)[1]) for t in titles]
        assert sum(counts) == sum(st["status"] == "done" for st in status["shapes"]), k
    assert text.count("<svg") == len(HIST_METRICS) and "<img" not in text.split("<h2>Shapes")[0]


def test_failures_grouped_by_reason(page):
    _, status, _, _, p = page
    failed = [st for st in status["shapes"] if st["status"] == "failed"]
    want = Counter(st["reason"] for st in failed)
    rows = p.tables["failures"]
    got = {r[0]: int(r[1]) for r in rows}
    assert got == dict(want)
    assert [int(r[1]) for r in rows] == sorted(want.values(), reverse=True)
    for r in rows:
        assert int(r[2]) == sum(st["transient"] for st in failed if st["reason"] == r[0])
        keys = [mf.shape_key(st["synset"], st["model_id"]) for st in failed if st["reason"] == r[0]]
        for key in keys[:EXAMPLES]:
            assert key in r[3]
        for key in keys[EXAMPLES:]:
            assert key not in r[3]
    assert "second line" not in " ".join(r[3] for r in rows)        # one line per message


def test_big_failure_groups_are_capped(tmp_path):
    status, info = rs.synthetic_status(50, seed=1)
    for i, st in enumerate(status["shapes"]):
        st.update(status="failed", reason="unreadable" if i < 45 else "degenerate", message=f"m{i}")
    text = render_report(tmp_path, status, info)
    p = _parse(text)
    rows = {r[0]: r for r in p.tables["failures"]}
    assert rows["unreadable"][1] == "45" and rows["degenerate"][1] == "5"
    assert f"first {EXAMPLES} of 45" in rows["unreadable"][3]
    assert rows["unreadable"][3].count(" m") == EXAMPLES


def test_crafted_names_cannot_break_out(page):
    out, status, _, text, p = page
    # exactly the page's three scripts: two JSON data blocks and the inline table script
    assert [(a.get("type"), a.get("id")) for a, _ in p.scripts] == [
        ("application/json", "status-data"), ("application/json", "shape-data"), (None, None)]
    assert "window.__pwned" not in p.scripts[2][1]
    assert "</script><script>" not in text and "<img src=x" not in text and "<b>bold" not in text
    assert "<script>alert(1)" not in text and "<!--" not in text
    names = [r[1] for r in _data(p)["rows"]]
    assert names == [st["model_id"] for st in status["shapes"]]          # exact round trip
    assert set(EVIL) <= set(names)
    # the static first page shows them as text
    shown = [r[0] for r in p.tables["shapes"]]
    for st, cell in zip(status["shapes"], shown):
        assert cell == " ".join(f"{st['synset']}/{st['model_id']}".split())


def test_every_link_is_a_quoted_relative_path(page):
    out, _, _, _, p = page
    assert p.urls
    real = {os.path.relpath(q, out) for q in out.rglob("preview.png")}
    for url in p.urls:
        assert url.startswith("./"), url
        assert "javascript:" not in url.lower(), url
        assert not any(c in url for c in "#?'\" <>"), url
        assert unquote(url[2:]) in real, url
    assert {unquote(u[2:]) for u in p.urls} == real       # all 8 previews are on page one
    d = _data(p)
    i = d["fields"].index("preview")
    for r in d["rows"]:
        if r[i] is not None:
            assert r[i].startswith("./") and unquote(r[i][2:]) in real
            assert not any(c in r[i] for c in "#?'\" <>")


@pytest.mark.skipif(rs.chromium_path() is None, reason="chromium not installed (apt-get install chromium)")
def test_page_renders_in_headless_chromium(page, tmp_path):
    pytest.importorskip("websockets", reason="the DevTools client needs the websockets package")
    from PIL import Image

    out, status, _, _, _ = page
    shot = tmp_path / "report.png"
    browser = rs.Browser(rs.chromium_path())
    try:
        res = browser.load((out / "report.html").resolve().as_uri(), screenshot=shot, expressions={
            "pwned": "typeof window.__pwned",
            "scripts": "document.scripts.length",
            "evil": "(function(){var q=document.getElementById('q'),s=document.getElementById('stf');"
                    "q.value='javascript:x';s.dispatchEvent(new Event('change'));"
                    "var r=Array.prototype.map.call(document.querySelectorAll('#shapes tbody tr b'),"
                    "function(b){return b.textContent});q.value='';s.dispatchEvent(new Event('change'));"
                    "return r})()",
            "failed_rows": "(function(){var s=document.getElementById('stf');s.value='failed';"
                           "s.dispatchEvent(new Event('change'));"
                           "var n=document.querySelectorAll('#shapes tbody tr').length;"
                           "s.value='';s.dispatchEvent(new Event('change'));return n})()",
            "page2": "(function(){document.getElementById('next').click();"
                     "return document.getElementById('pageinfo').textContent})()",
            "urls": "Array.prototype.map.call(document.querySelectorAll('[src],[href]'),"
                    "function(e){return e.getAttribute('src')||e.getAttribute('href')})",
        })
    finally:
        browser.close()
    assert res["rows_rendered"] == PAGE_SIZE and res["imgs_in_table"] == 8
    assert f"of {N}" in res["pageinfo"]
    assert res["pwned"] == "undefined" and res["scripts"] == 3
    assert res["evil"] == ["javascript:x"]
    assert res["failed_rows"] == status["failed"]
    assert res["page2"].startswith(f"rows {PAGE_SIZE + 1}\u2013{2 * PAGE_SIZE} of {N}")
    assert res["urls"] == [] and res["loadEventEnd"] < 10_000       # page 2 has no previews
    img = Image.open(shot).convert("RGB")
    assert img.width == 1400 and img.height > 1000
    colors = img.getcolors(maxcolors=1 << 20)
    top = max(colors)[0] / (img.width * img.height)
    assert len(colors) > 50 and top < 0.95, (len(colors), top)          # not blank


@pytest.mark.slow
def test_build_finish_publishes_report_link_and_synset_table(tmp_path, prefect_harness):
    """tetrapipe.flows.build._finish (against a real Prefect API): the report artifact links
    OUT/report.html under TETRAPIPE_REPORT_URL, and the markdown summary carries the per-synset table."""
    from prefect import flow
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId

    from tetrapipe.flows import build
    from tetrapipe.pipeline.shapenet import ShapeRecord

    src, out = tmp_path / "src", tmp_path / "out"
    out.mkdir()
    records = [ShapeRecord(synset=s, synset_name=s, model_id=m, path=src / s / m / "model.obj",
                           split=None, root=src)
               for s, m in (("03001627", "a"), ("03001627", "b"), ("s|x", "c"))]
    info = {"config_hash": "c" * 16, "grid_hash": "g" * 16, "num_vertices": 100,
            "source": str(src), "preset": "toy", "resolution": 16}

    @flow
    def finish_only():
        progress = build._Progress(len(records), out)
        return build._finish(out, records, info, mf.QualityGate(), progress, False, 1.0)

    with mock.patch.dict(os.environ, {REPORT_URL_ENV: "https://data.example/sets/"}):
        summary = finish_only()
    with get_client(sync_client=True) as client:
        arts = client.read_artifacts(artifact_filter=ArtifactFilter(
            flow_run_id=ArtifactFilterFlowRunId(any_=[summary["flow_run_id"]])))
    by_key = {a.key: a for a in arts}
    report = by_key[artifact_key("report", out)].data
    assert f"[report.html](https://data.example/sets/{out.name}/report.html)" in report
    assert "| s\\|x/c | pending |" in report        # the worst-shapes table, names escaped
    assert (out / "report.html").is_file()
    md = by_key[artifact_key("summary", out)].data
    table = md.split("## Per synset", 1)[1].strip().splitlines()
    assert table[0].startswith("| synset | shapes | done |")
    assert table[2].startswith("| 03001627 | 2 | 0 | 0 | 0 | 0 | 2 |")
    assert table[3].startswith("| s\\|x | 1 | 0 | 0 | 0 | 0 | 1 |")
