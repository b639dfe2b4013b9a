"""OUT/report.html: one self-contained page (inline CSS and JS, no network) per build.

Sections: summary (counts, config, timing), a sortable table of per-shape metrics (click a
header; click again to reverse), the failures with their reasons and messages, and a gallery
of thumbnails, each record's preview.png linked relatively (top row ground truth, bottom row
the fit: layer-1 colour, layer-1 normals, layer-2 colour, layer-2 normals).
"""
from __future__ import annotations

import datetime as _dt
import html
import json
import os
from pathlib import Path
from urllib.parse import quote

from pipeline import atomic
from pipeline import manifest as mf
from pipeline.store import PREVIEW_NAME

#: metric columns of the table: (key in meta metrics, header, format, higher is better)
COLUMNS = (("fscore_h", "F@h", "{:.3f}", True), ("fscore_half_h", "F@h/2", "{:.3f}", True),
           ("chamfer_l1", "CD-L1", "{:.4f}", False), ("normal_consistency", "NC", "{:.3f}", True),
           ("silhouette_iou", "IoU", "{:.3f}", True), ("depth_l1", "depth L1", "{:.4f}", False),
           ("color_psnr", "PSNR", "{:.1f}", True))

_CSS = """
body{font:14px/1.45 system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:24px;color:#1d2330;background:#f6f7f9}
h1{font-size:22px;margin:0 0 4px}h2{font-size:17px;margin:28px 0 8px}
.sub{color:#5b6475;margin-bottom:16px}.sub code{background:#eceef2;padding:1px 4px;border-radius:3px}
.cards{display:flex;gap:12px;flex-wrap:wrap}.card{background:#fff;border:1px solid #dde1e8;border-radius:8px;padding:10px 16px;min-width:96px}
.card b{display:block;font-size:24px}.card span{color:#5b6475;font-size:12px;text-transform:uppercase;letter-spacing:.04em}
.card.done b{color:#1b7f3b}.card.failed b{color:#b42318}.card.low b{color:#b54708}.card.stale b{color:#6941c6}
table{border-collapse:collapse;background:#fff;border:1px solid #dde1e8;width:100%}
th,td{padding:5px 8px;border-bottom:1px solid #eceef2;text-align:left;vertical-align:middle}
th{background:#eef0f4;position:sticky;top:0;white-space:nowrap}
table.sortable th{cursor:pointer;user-select:none}table.sortable th:hover{background:#e2e6ee}
th.asc::after{content:" \\25B2";font-size:10px}th.desc::after{content:" \\25BC";font-size:10px}
td.num{text-align:right;font-variant-numeric:tabular-nums}
tr.low td{background:#fff6e5}tr.failed td{background:#fdecea}tr.stale td,tr.pending td{color:#6b7280}
.badge{display:inline-block;border-radius:10px;padding:0 8px;font-size:12px;background:#e5e7eb}
.badge.done{background:#d1fadf;color:#05603a}.badge.failed{background:#fee4e2;color:#912018}
.badge.low{background:#fef0c7;color:#93370d}.badge.stale{background:#ebe9fe;color:#5925dc}
img.thumb{height:56px;border:1px solid #dde1e8;border-radius:3px;background:#fff}
pre{margin:0;white-space:pre-wrap;font-size:12px;max-height:7em;overflow:auto}
.gallery{display:grid;grid-template-columns:repeat(auto-fill,minmax(330px,1fr));gap:12px}
.tile{background:#fff;border:1px solid #dde1e8;border-radius:8px;padding:8px}
.tile img{width:100%;image-rendering:auto;border-radius:4px}.tile .cap{font-size:12px;color:#5b6475;display:flex;justify-content:space-between}
.rowlab{font-size:11px;color:#5b6475}
"""

_JS = """
document.querySelectorAll('table.sortable').forEach(function(t){
  t.querySelectorAll('th').forEach(function(th,i){
    th.addEventListener('click',function(){
      var asc=!th.classList.contains('asc');
      t.querySelectorAll('th').forEach(function(h){h.classList.remove('asc','desc')});
      th.classList.add(asc?'asc':'desc');
      var body=t.tBodies[0],rows=Array.prototype.slice.call(body.rows);
      rows.sort(function(a,b){
        var x=a.cells[i].getAttribute('data-v'),y=b.cells[i].getAttribute('data-v');
        var nx=parseFloat(x),ny=parseFloat(y),r;
        if(x===''&&y!=='')return 1; if(y===''&&x!=='')return -1;
        if(!isNaN(nx)&&!isNaN(ny))r=nx-ny;else r=String(x).localeCompare(String(y));
        return asc?r:-r;});
      rows.forEach(function(r){body.appendChild(r)});
    });
  });
});
"""


def _e(x) -> str:
    return html.escape("" if x is None else str(x))


def rel_url(rel: str | Path) -> str:
    """A relative URL for the relative path `rel`: every component percent-quoted (so a folder
    named `javascript:...`, or one with `#`, `?` or `%`, stays a path) behind `./`."""
    parts = [c for c in str(rel).replace(os.sep, "/").split("/") if c not in ("", ".")]
    return "./" + "/".join(quote(c, safe="") for c in parts)


def _num(v, fmt: str) -> tuple[str, str]:
    if isinstance(v, (int, float)) and v == v:
        return fmt.format(v), repr(float(v))
    return "", ""


def _status_badge(st: dict) -> str:
    s = st["status"]
    if s == "done" and st.get("low_quality"):
        return '<span class="badge done">done</span> <span class="badge low">low quality</span>'
    return f'<span class="badge {_e(s)}">{_e(s)}</span>'


def render_report(out: str | Path, status: dict, info: dict | None = None) -> str:
    """The report's HTML. status: pipeline.manifest.summarize() output; info: build.json."""
    out = Path(out)
    info = info or {}
    summary = info.get("summary") or {}
    shapes = status.get("shapes", [])
    when = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")

    def preview(st: dict) -> str | None:
        p = mf.record_folder(out, st["synset"], st["model_id"]) / PREVIEW_NAME
        return rel_url(os.path.relpath(p, out)) if p.is_file() else None

    cards = [("done", status.get("done", 0), "done"), ("low", status.get("low_quality", 0), "low quality"),
             ("failed", status.get("failed", 0), "failed"), ("stale", status.get("stale", 0), "stale"),
             ("", status.get("pending", 0), "pending")]
    if summary:
        cards += [("", summary.get("fitted", 0), "fitted this run"),
                  ("", summary.get("skipped", 0), "skipped (done)"),
                  *([("", summary["rescored"], "re-scored (no refit)")]
                    if summary.get("rescored") else []),
                  ("", f"{summary.get('seconds', 0):.0f} s", "this run's time")]
    parts = [f"<!doctype html><html lang=en><head><meta charset=utf-8>"
             f"<title>tetrapipe dataset report: {_e(out.name)}</title>"
             f"<meta name=viewport content='width=device-width,initial-scale=1'>"
             f"<style>{_CSS}</style></head><body>",
             f"<h1>Dataset report: {_e(out.name)}</h1>",
             f"<div class=sub>source <code>{_e(info.get('source'))}</code> &middot; preset "
             f"<code>{_e(info.get('preset'))}</code> &middot; grid R={_e(info.get('resolution'))} "
             f"(<code>{_e(str(info.get('grid_hash', ''))[:12])}</code>) &middot; config "
             f"<code>{_e(info.get('config_hash'))}</code> &middot; quality gate "
             f"<code>{_e(_gate_text(info.get('quality')))}</code> &middot; {_e(when)}</div>",
             "<h2>Summary</h2><div class=cards>"]
    parts += [f"<div class='card {cls}'><b>{_e(v)}</b><span>{_e(lab)}</span></div>"
              for cls, v, lab in cards]
    parts.append("</div>")

    # metrics table
    parts.append("<h2>Shapes</h2><table class=sortable id=metrics><thead><tr>"
                 "<th>shape</th><th>split</th><th>status</th>"
                 + "".join(f"<th>{_e(h)}</th>" for _, h, _, _ in COLUMNS)
                 + "<th>oracle F@h</th><th>fit s</th><th>computed</th><th>preview</th>"
                 "</tr></thead><tbody>")
    for st in shapes:
        cls = "low" if st.get("low_quality") else st["status"]
        m = st.get("metrics") or {}
        cells = [f"<td data-v='{_e(st['synset'])}/{_e(st['model_id'])}'>{_e(st['synset'])}/"
                 f"<b>{_e(st['model_id'])}</b></td>",
                 f"<td data-v='{_e(st.get('split') or '')}'>{_e(st.get('split') or '')}</td>",
                 f"<td data-v='{_e(st['status'])}{' low' if st.get('low_quality') else ''}'>{_status_badge(st)}</td>"]
        show = st["status"] in ("done", "stale")
        for key, _, fmt, _ in COLUMNS:
            txt, v = _num(m.get(key), fmt) if show else ("", "")
            cells.append(f"<td class=num data-v='{v}'>{txt}</td>")
        txt, v = _num((m.get("oracle") or {}).get("fscore_h"), "{:.3f}") if show else ("", "")
        cells.append(f"<td class=num data-v='{v}'>{txt}</td>")
        txt, v = _num(st.get("fit_seconds"), "{:.1f}") if show else ("", "")
        cells.append(f"<td class=num data-v='{v}'>{txt}</td>")
        cells.append(f"<td data-v='{_e(st.get('computed_at') or '')}'>{_e((st.get('computed_at') or '')[:19])}</td>")
        pv = preview(st)
        cells.append(f"<td data-v=''><a href='{_e(pv)}'><img class=thumb loading=lazy src='{_e(pv)}' "
                     f"alt='preview'></a></td>" if pv else "<td data-v=''></td>")
        parts.append(f"<tr class='{_e(cls)}'>" + "".join(cells) + "</tr>")
    parts.append("</tbody></table>")

    # failures
    failed = [st for st in shapes if st["status"] == "failed"]
    parts.append(f"<h2>Failures ({len(failed)})</h2>")
    if failed:
        parts.append("<table class=sortable><thead><tr><th>shape</th><th>reason</th>"
                     "<th>message</th><th>retried next build</th></tr></thead><tbody>")
        for st in failed:
            parts.append(f"<tr class=failed><td data-v='{_e(st['model_id'])}'>{_e(st['synset'])}/"
                         f"<b>{_e(st['model_id'])}</b></td><td data-v='{_e(st.get('reason'))}'>"
                         f"<span class='badge failed'>{_e(st.get('reason'))}</span></td>"
                         f"<td data-v=''><pre>{_e(st.get('message'))}</pre></td>"
                         f"<td data-v='{int(bool(st.get('transient')))}'>"
                         f"{'yes (transient)' if st.get('transient') else 'no'}</td></tr>")
        parts.append("</tbody></table>")
    else:
        parts.append("<p>None.</p>")
    low = [st for st in shapes if st.get("low_quality")]
    if low:
        parts.append(f"<h2>Low quality ({len(low)})</h2><ul>")
        parts += [f"<li>{_e(st['synset'])}/<b>{_e(st['model_id'])}</b>: "
                  f"{_e('; '.join(st.get('quality_issues') or []))}</li>" for st in low]
        parts.append("</ul>")

    # gallery
    tiles = [(st, preview(st)) for st in shapes if st["status"] in ("done", "stale")]
    tiles = [(st, pv) for st, pv in tiles if pv]
    parts.append("<h2>Thumbnails: ground truth (top) vs fit (bottom)</h2>"
                 "<div class=rowlab>columns: layer-1 colour, layer-1 normals, layer-2 colour, "
                 "layer-2 normals (one held-out view)</div><div class=gallery>")
    for st, pv in tiles:
        f = (st.get("metrics") or {}).get("fscore_h")
        ftxt = f"F@h {f:.3f}" if isinstance(f, (int, float)) else ""
        parts.append(f"<div class=tile><a href='{_e(pv)}'><img loading=lazy src='{_e(pv)}' "
                     f"alt='{_e(st['model_id'])}'></a><div class=cap><span>{_e(st['synset'])}/"
                     f"<b>{_e(st['model_id'])}</b></span><span>{_status_badge(st)} {_e(ftxt)}</span>"
                     f"</div></div>")
    parts.append("</div>")
    parts.append(f"<script type='application/json' id=status-data>"
                 f"{html.escape(json.dumps({k: status.get(k) for k in ('done', 'failed', 'stale', 'pending', 'low_quality')}))}"
                 f"</script><script>{_JS}</script></body></html>\n")
    return "".join(parts)


def _gate_text(q: dict | None) -> str:
    g = mf.QualityGate.from_dict(q)
    return ", ".join([f"{k}>={v:g}" for k, v in g.minimum.items()]
                     + [f"{k}<={v:g}" for k, v in g.maximum.items()]) or "none"


def write_report(out: str | Path, status: dict, info: dict | None = None) -> Path:
    """Write OUT/report.html atomically; returns its path."""
    path = Path(out) / "report.html"
    atomic.write_text(path, render_report(out, status, info))
    return path
