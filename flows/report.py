"""OUT/report.html: one self-contained page (inline CSS, SVG and JS, no network) per build,
built to open quickly at ShapeNet scale (50,000 records).

Sections:
- summary: counts, config, this run's timing;
- per synset: done / low quality / failed / stale / pending counts and median metrics;
- metric distributions: small inline SVG histograms (no JS library);
- failures grouped by reason (counts, the first examples of each with a one-line message), and
  low-quality records grouped by the check they fail;
- the per-shape table, paginated: the records are embedded once as compact JSON (a
  `<script type="application/json">` element, `<`, `>` and `&` escaped so no name can close it)
  and a small inline script renders one page at a time (sort by a column, text and status
  filters). The first page is also in the HTML itself (the page reads without JS), and a
  thumbnail (`loading=lazy`) exists only for the rows on the visible page.

Every href/src is a `./`-prefixed, percent-quoted relative path (`rel_url`); all text is
HTML-escaped (jinja2 autoescaping); the JS writes names with textContent only.
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import os
import statistics
from pathlib import Path
from urllib.parse import quote

import jinja2
from markupsafe import Markup

from tetrapipe.flows.artifacts import md_escape
from tetrapipe.pipeline import atomic
from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.store import PREVIEW_NAME

#: metric columns of the table: (key in meta metrics, header, format, higher is better)
COLUMNS = (("fscore_h", "F@h", "{:.3f}", True), ("fscore_half_h", "F@h/2", "{:.3f}", True),
           ("chamfer_l1", "CD-L1", "{:.4f}", False), ("normal_consistency", "NC", "{:.3f}", True),
           ("silhouette_iou", "IoU", "{:.3f}", True), ("depth_l1", "depth L1", "{:.4f}", False),
           ("color_psnr", "PSNR", "{:.1f}", True))
_FMT = {k: f for k, _, f, _ in COLUMNS}
_HEAD = {k: h for k, h, _, _ in COLUMNS}

#: metrics with a median in the per-synset tables (HTML and markdown)
SYNSET_METRICS = ("chamfer_l1", "fscore_h", "fscore_half_h", "color_psnr")
#: metrics with a histogram
HIST_METRICS = ("chamfer_l1", "fscore_h", "fscore_half_h", "normal_consistency", "color_psnr")
HIST_BINS = 30
#: rows per page of the per-shape table (also the rows written into the HTML itself)
PAGE_SIZE = 100
#: examples listed per failure reason / low-quality check
EXAMPLES = 20

#: the row status codes of the embedded JSON (index into this tuple)
ROW_STATUSES = ("done", "low", "failed", "stale", "pending", "skipped")
#: the embedded JSON's columns, in order (one array per record)
ROW_FIELDS = ("synset", "model_id", "split", "status", *[k for k, _, _, _ in COLUMNS],
              "oracle_fscore_h", "fit_seconds", "computed_at", "preview", "note")


def rel_url(rel: str | Path) -> str:
    """A relative URL for the relative path `rel`: every component percent-quoted (so a folder
    named `javascript:...`, or one with `#`, `?` or `%`, stays a path) behind `./`."""
    parts = [c for c in str(rel).replace(os.sep, "/").split("/") if c not in ("", ".")]
    return "./" + "/".join(quote(c, safe="") for c in parts)


def _get(st, key, default=None):
    """A field of a status entry: a dict (status document) or a ShapeState."""
    if isinstance(st, dict):
        return st.get(key, default)
    return getattr(st, key, default)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _status(st) -> str:
    """A shape's status, "skipped" for a model folder without a mesh (a ShapeState says
    failed / missing_mesh; summarize()'s dicts already say skipped)."""
    return mf.reported_status(_get(st, "status"), _get(st, "reason"))


def _row_status(st) -> str:
    s = _status(st)
    return "low" if s == "done" and _get(st, "low_quality") else s


def _one_line(text, limit: int = 200) -> str:
    lines = str(text or "").strip().splitlines()
    s = lines[0] if lines else ""
    return s if len(s) <= limit else s[:limit - 1] + "\u2026"


def _fmt(key: str, v) -> str:
    return _FMT.get(key, "{:.4g}").format(v) if _finite(v) else ""


# ---------------------------------------------------------------------------- aggregates
def synset_summary(shapes) -> list[dict]:
    """Per synset (sorted): {"synset", "shapes", "done", "low_quality", "failed", "stale",
    "pending", "skipped" (no mesh), "median": {metric: median over done records (low quality included) or None}}.
    `shapes`: status-document entries (dicts) or ShapeStates."""
    groups: dict[str, dict] = {}
    values: dict[str, dict[str, list]] = {}
    for st in shapes:
        syn = _get(st, "synset") or ""
        g = groups.get(syn)
        if g is None:
            g = groups[syn] = {"synset": syn, "shapes": 0, "done": 0, "low_quality": 0,
                               "failed": 0, "stale": 0, "pending": 0, "skipped": 0}
            values[syn] = {k: [] for k in SYNSET_METRICS}
        g["shapes"] += 1
        s = _status(st)
        if s in g:
            g[s] += 1
        if s == "done":
            g["low_quality"] += bool(_get(st, "low_quality"))
            m = _get(st, "metrics") or {}
            for k in SYNSET_METRICS:
                if _finite(m.get(k)):
                    values[syn][k].append(m[k])
    out = []
    for syn in sorted(groups):
        g = groups[syn]
        g["median"] = {k: (statistics.median(v) if v else None) for k, v in values[syn].items()}
        out.append(g)
    return out


def synset_table_markdown(states) -> str:
    """The per-synset table as GitHub markdown (names escaped with md_escape): counts and
    median metrics over done records. `states`: ShapeStates or status-document dicts."""
    rows = synset_summary(states)
    head = ["synset", "shapes", "done", "low quality", "failed", "stale", "pending",
            "skipped (no mesh)", *[f"median {_HEAD[k]}" for k in SYNSET_METRICS]]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for g in rows:
        cells = [md_escape(g["synset"]) if g["synset"] else "(no synset)",
                 *[str(g[k]) for k in ("shapes", "done", "low_quality", "failed", "stale", "pending",
                                       "skipped")],
                 *[_fmt(k, g["median"][k]) for k in SYNSET_METRICS]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _quantile(sorted_vals: list, q: float) -> float:
    i = q * (len(sorted_vals) - 1)
    lo = int(math.floor(i))
    hi = min(lo + 1, len(sorted_vals) - 1)
    return sorted_vals[lo] + (sorted_vals[hi] - sorted_vals[lo]) * (i - lo)


def histogram(values, bins: int = HIST_BINS) -> dict | None:
    """Counts of `values` in `bins` equal bins over their 0.5-99.5 percentile range (values
    outside fall in the end bins): {"lo", "hi", "counts", "n", "median", "clipped"}."""
    v = sorted(x for x in values if _finite(x))
    if not v:
        return None
    lo, hi = _quantile(v, 0.005), _quantile(v, 0.995)
    if not hi > lo:
        lo, hi = v[0], v[-1]
    if not hi > lo:
        pad = abs(lo) * 0.05 or 0.5
        lo, hi = lo - pad, hi + pad
    counts = [0] * bins
    width = (hi - lo) / bins
    clipped = 0
    for x in v:
        i = int((x - lo) / width)
        if i < 0 or i >= bins:
            clipped += not (x == hi)
            i = 0 if i < 0 else bins - 1
        counts[i] += 1
    return {"lo": lo, "hi": hi, "counts": counts, "n": len(v), "median": statistics.median(v),
            "clipped": clipped}


def _hist_svg(key: str, h: dict, gate: mf.QualityGate) -> dict:
    """Geometry of one histogram for the template (all numbers; the template writes the SVG)."""
    W, H, top, bottom = 300, 120, 6, 96
    peak = max(h["counts"]) or 1
    bw = W / len(h["counts"])
    width = (h["hi"] - h["lo"]) / len(h["counts"])
    bars = []
    for i, c in enumerate(h["counts"]):
        bh = (bottom - top) * c / peak
        a, b = h["lo"] + i * width, h["lo"] + (i + 1) * width
        bars.append({"x": round(i * bw + 0.5, 1), "y": round(bottom - bh, 1),
                     "w": round(bw - 1, 1), "h": round(bh, 1),
                     "title": f"{_fmt(key, a) or a}\u2013{_fmt(key, b) or b}: {c}"})

    def xpos(v):
        return round(min(max((v - h["lo"]) / (h["hi"] - h["lo"]), 0.0), 1.0) * W, 1)

    lines = [{"x": xpos(h["median"]), "cls": "median", "title": f"median {_fmt(key, h['median'])}"}]
    for name, lim in (*gate.minimum.items(), *gate.maximum.items()):
        if name == key and _finite(lim):
            lines.append({"x": xpos(lim), "cls": "gate", "title": f"quality gate {lim:g}"})
    return {"key": key, "label": _HEAD.get(key, key), "w": W, "h": H, "bottom": bottom,
            "bars": bars, "lines": lines, "n": h["n"], "median": _fmt(key, h["median"]),
            "lo": _fmt(key, h["lo"]), "hi": _fmt(key, h["hi"]), "clipped": h["clipped"]}


def _failure_groups(shapes) -> list[dict]:
    groups: dict[str, dict] = {}
    for st in shapes:
        if _status(st) != "failed":
            continue
        reason = str(_get(st, "reason") or "unknown")
        g = groups.setdefault(reason, {"reason": reason, "count": 0, "transient": 0, "examples": []})
        g["count"] += 1
        g["transient"] += bool(_get(st, "transient"))
        if len(g["examples"]) < EXAMPLES:
            g["examples"].append({"key": mf.shape_key(_get(st, "synset") or "", _get(st, "model_id")),
                                  "message": _one_line(_get(st, "message")),
                                  "transient": bool(_get(st, "transient"))})
    return sorted(groups.values(), key=lambda g: (-g["count"], g["reason"]))


def _low_groups(shapes) -> list[dict]:
    groups: dict[str, dict] = {}
    for st in shapes:
        if _get(st, "status") != "done" or not _get(st, "low_quality"):
            continue
        issues = list(_get(st, "quality_issues") or []) or ["unspecified"]
        for check in sorted({str(i).split(" ", 1)[0] for i in issues}):
            g = groups.setdefault(check, {"check": check, "count": 0, "examples": []})
            g["count"] += 1
            if len(g["examples"]) < EXAMPLES:
                g["examples"].append({"key": mf.shape_key(_get(st, "synset") or "", _get(st, "model_id")),
                                      "message": _one_line("; ".join(map(str, issues)))})
    return sorted(groups.values(), key=lambda g: (-g["count"], g["check"]))


def _compact(v):
    """A metric for the embedded JSON: 4 significant digits, None when not finite."""
    if type(v) is float:
        return float(f"{v:.4g}") if math.isfinite(v) else None
    return v if _finite(v) else None


def script_json(obj) -> Markup:
    """`obj` as compact JSON safe inside a <script> element: `<`, `>` and `&` (and, through
    ensure_ascii, every non-ASCII character) as \\u escapes, so no string in it can end the
    element or open a comment; NaN/inf are not allowed (JSON.parse rejects them)."""
    text = json.dumps(obj, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    text = text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
    return Markup(text)


# ---------------------------------------------------------------------------- template
_CSS = """
body{font:14px/1.45 system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:24px;color:#1d2330;background:#f6f7f9}
h1{font-size:22px;margin:0 0 4px}h2{font-size:17px;margin:28px 0 8px}
.sub{color:#5b6475;margin-bottom:16px}.sub code,li code,td code{background:#eceef2;padding:1px 4px;border-radius:3px}
.cards{display:flex;gap:12px;flex-wrap:wrap}.card{background:#fff;border:1px solid #dde1e8;border-radius:8px;padding:10px 16px;min-width:96px}
.card b{display:block;font-size:24px}.card span{color:#5b6475;font-size:12px;text-transform:uppercase;letter-spacing:.04em}
.card.done b{color:#1b7f3b}.card.failed b{color:#b42318}.card.low b{color:#b54708}.card.stale b{color:#6941c6}
table{border-collapse:collapse;background:#fff;border:1px solid #dde1e8;width:100%}
th,td{padding:4px 7px;border-bottom:1px solid #eceef2;text-align:left;vertical-align:middle}
th{background:#eef0f4;position:sticky;top:0;white-space:nowrap}
#shapes th[data-col]{cursor:pointer;user-select:none}#shapes th[data-col]:hover{background:#e2e6ee}
th.asc::after{content:" \\25B2";font-size:10px}th.desc::after{content:" \\25BC";font-size:10px}
td.num,th.num{text-align:right;font-variant-numeric:tabular-nums}
tr.low td{background:#fff6e5}tr.failed td{background:#fdecea}tr.stale td,tr.pending td,tr.skipped td{color:#6b7280}
.badge{display:inline-block;border-radius:10px;padding:0 8px;font-size:12px;background:#e5e7eb}
.badge.done{background:#d1fadf;color:#05603a}.badge.failed{background:#fee4e2;color:#912018}
.badge.low{background:#fef0c7;color:#93370d}.badge.stale{background:#ebe9fe;color:#5925dc}
img.thumb{height:56px;border:1px solid #dde1e8;border-radius:3px;background:#fff;display:block}
#shapes.big img.thumb{height:170px}
td.note{font-size:12px;color:#5b6475;max-width:18em;overflow:hidden;text-overflow:ellipsis;white-space:nowrap}
.hists{display:flex;flex-wrap:wrap;gap:12px}.hist{background:#fff;border:1px solid #dde1e8;border-radius:8px;padding:8px 10px}
.hist .t{font-weight:600}.hist .c{font-size:12px;color:#5b6475}
.hist rect{fill:#5470c6}.hist rect:hover{fill:#2e4a9e}.hist line.median{stroke:#1d2330;stroke-dasharray:3 2}
.hist line.gate{stroke:#b42318}.hist text{font-size:10px;fill:#5b6475}
details{margin:2px 0}summary{cursor:pointer;color:#3b5bdb}ul.ex{margin:4px 0 4px 18px;padding:0;font-size:12px}
.controls{display:flex;gap:10px;align-items:center;flex-wrap:wrap;margin:0 0 8px}
.controls input[type=search]{width:22em;padding:4px 6px}.controls button{padding:3px 10px}
.muted{color:#5b6475;font-size:12px}.scroll{overflow-x:auto;max-width:100%}
#shapes{font-size:13px}#shapes td{white-space:nowrap}#shapes td .badge{margin-right:2px}
"""

_JS = r"""
(function(){
var el=document.getElementById('shape-data');if(!el)return;
var D=JSON.parse(el.textContent),R=D.rows,F=D.fields,ST=D.statuses,DEC=D.decimals;
var C={};F.forEach(function(f,i){C[f]=i});
var tbody=document.querySelector('#shapes tbody'),info=document.getElementById('pageinfo');
var qIn=document.getElementById('q'),stIn=document.getElementById('stf'),szIn=document.getElementById('size');
var view=[],page=0,size=+szIn.value||100,sortCol=-1,asc=true,hay=null;
function h(i){if(!hay)hay=new Array(R.length);var s=hay[i];if(s===undefined){var r=R[i];
 s=hay[i]=(r[0]+'/'+r[1]+' '+(r[2]||'')+' '+ST[r[3]]+' '+(r[C.note]||'')).toLowerCase();}return s;}
function cmp(a,b){var x,y;if(sortCol===0){x=R[a][0]+'/'+R[a][1];y=R[b][0]+'/'+R[b][1];}
 else{x=R[a][sortCol];y=R[b][sortCol];}
 if(x===null||x===undefined||x===''){return (y===null||y===undefined||y==='')?a-b:1;}
 if(y===null||y===undefined||y==='')return -1;
 var r=x<y?-1:x>y?1:a-b;return asc?r:-r;}
function apply(){var q=qIn.value.trim().toLowerCase(),sf=stIn.value,out=[];
 for(var i=0;i<R.length;i++){var s=ST[R[i][3]];
  if(sf&&!(s===sf||(sf==='done'&&s==='low')))continue;
  if(q&&h(i).indexOf(q)<0)continue;out.push(i);}
 if(sortCol>=0)out.sort(cmp);view=out;page=0;render();}
function td(tr,text,cls){var c=document.createElement('td');if(cls)c.className=cls;
 if(text!==null&&text!==undefined)c.textContent=text;tr.appendChild(c);return c;}
function num(v,d){return (typeof v==='number')?v.toFixed(d):'';}
function render(){var pages=Math.max(1,Math.ceil(view.length/size));if(page>=pages)page=pages-1;
 var frag=document.createDocumentFragment(),a=page*size,b=Math.min(view.length,a+size);
 for(var k=a;k<b;k++){var r=R[view[k]],s=ST[r[3]],tr=document.createElement('tr');tr.className=s;
  var c=td(tr,r[0]?r[0]+'/':'');var bb=document.createElement('b');bb.textContent=r[1];c.appendChild(bb);
  c=td(tr,null);var u=r[C.preview];
  if(typeof u==='string'&&u.slice(0,2)==='./'){var an=document.createElement('a');an.href=u;
   var im=document.createElement('img');im.className='thumb';im.loading='lazy';im.alt='preview';
   im.src=u;an.appendChild(im);c.appendChild(an);}
  td(tr,r[2]||'');c=td(tr,null);
  if(s==='low'){c.innerHTML='<span class="badge done">done</span> <span class="badge low">low quality</span>';}
  else{var sp=document.createElement('span');sp.className='badge '+s;sp.textContent=s;c.appendChild(sp);}
  var show=(s==='done'||s==='low'||s==='stale');
  for(var j=4;j<C.computed_at;j++)td(tr,show?num(r[j],DEC[j-4]):'','num');
  td(tr,(r[C.computed_at]||'').slice(0,16).replace('T',' '));
  c=td(tr,r[C.note]||'','note');if(r[C.note])c.title=r[C.note];
  frag.appendChild(tr);}
 tbody.textContent='';tbody.appendChild(frag);
 info.textContent=view.length?('rows '+(a+1)+'\u2013'+b+' of '+view.length+' (page '+(page+1)+' of '+pages+')'
  +(view.length<R.length?', filtered from '+R.length:'')):('no rows match (of '+R.length+')');}
var timer=null;qIn.addEventListener('input',function(){clearTimeout(timer);timer=setTimeout(apply,150);});
stIn.addEventListener('change',apply);
szIn.addEventListener('change',function(){size=+szIn.value||100;page=0;render();});
function go(p){page=p;render();}
document.getElementById('first').onclick=function(){go(0)};
document.getElementById('prev').onclick=function(){go(Math.max(0,page-1))};
document.getElementById('next').onclick=function(){go(page+1)};
document.getElementById('last').onclick=function(){go(1e9)};
document.getElementById('big').onchange=function(){document.getElementById('shapes').classList.toggle('big',this.checked)};
var ths=document.querySelectorAll('#shapes th[data-col]');
Array.prototype.forEach.call(ths,function(th){th.addEventListener('click',function(){
 var col=+th.getAttribute('data-col');asc=(sortCol===col)?!asc:true;sortCol=col;
 Array.prototype.forEach.call(ths,function(x){x.classList.remove('asc','desc')});
 th.classList.add(asc?'asc':'desc');apply();});});
apply();
})();
"""

_TEMPLATE = r"""<!doctype html><html lang=en><head><meta charset=utf-8>
<title>tetrapipe dataset report: {{ name }}</title>
<meta name=viewport content="width=device-width,initial-scale=1">
<style>{{ css }}</style></head><body>
<h1>Dataset report: {{ name }}</h1>
<div class=sub>source <code>{{ info.source }}</code> &middot; preset <code>{{ info.preset }}</code>
&middot; grid R={{ info.resolution }} (<code>{{ grid_hash }}</code>) &middot; config
<code>{{ info.config_hash }}</code> &middot; quality gate <code>{{ gate }}</code> &middot; {{ when }}</div>
<h2>Summary</h2><div class=cards>
{%- for cls, v, lab in cards %}<div class="card {{ cls }}"><b>{{ v }}</b><span>{{ lab }}</span></div>{% endfor -%}
</div>

<h2>Per synset ({{ synsets|length }})</h2>
<table id=synsets><thead><tr><th>synset</th><th class=num>shapes</th><th class=num>done</th>
<th class=num>low quality</th><th class=num>failed</th><th class=num>stale</th><th class=num>pending</th><th class=num>skipped (no mesh)</th>
{%- for k in synset_metrics %}<th class=num>median {{ heads[k] }}</th>{% endfor %}</tr></thead><tbody>
{%- for g in synsets %}
<tr><td>{% if g.synset %}{{ g.synset }}{% else %}<span class=muted>(no synset)</span>{% endif %}</td>
<td class=num>{{ g.shapes }}</td><td class=num>{{ g.done }}</td><td class=num>{{ g.low_quality }}</td>
<td class=num>{{ g.failed }}</td><td class=num>{{ g.stale }}</td><td class=num>{{ g.pending }}</td><td class=num>{{ g.skipped }}</td>
{%- for k in synset_metrics %}<td class=num>{{ fmt(k, g.median[k]) }}</td>{% endfor %}</tr>
{%- endfor %}
</tbody></table>

<h2>Metric distributions (done records)</h2>
{%- if hists %}
<div class=hists>
{%- for h in hists %}
<div class=hist id="hist-{{ h.key }}"><div class=t>{{ h.label }}</div>
<div class=c>n={{ h.n }}, median {{ h.median }}{% if h.clipped %}, {{ h.clipped }} outside the range in the end bins{% endif %}</div>
<svg xmlns="http://www.w3.org/2000/svg" width="{{ h.w }}" height="{{ h.h }}" viewBox="0 0 {{ h.w }} {{ h.h }}" role=img aria-label="histogram of {{ h.label }}">
{%- for b in h.bars %}<rect x="{{ b.x }}" y="{{ b.y }}" width="{{ b.w }}" height="{{ b.h }}"><title>{{ b.title }}</title></rect>{% endfor %}
{%- for l in h.lines %}<line class="{{ l.cls }}" x1="{{ l.x }}" x2="{{ l.x }}" y1="0" y2="{{ h.bottom }}"><title>{{ l.title }}</title></line>{% endfor %}
<line x1="0" x2="{{ h.w }}" y1="{{ h.bottom }}" y2="{{ h.bottom }}" stroke="#9aa3b2"/>
<text x="0" y="{{ h.bottom + 14 }}">{{ h.lo }}</text><text x="{{ h.w }}" y="{{ h.bottom + 14 }}" text-anchor="end">{{ h.hi }}</text>
</svg></div>
{%- endfor %}
</div><div class=muted>Dashed: median; red: the quality gate's threshold. The range is the 0.5&ndash;99.5 percentile.</div>
{%- else %}<p>No done records.</p>{% endif %}

<h2>Failures ({{ n_failed }})</h2>
{%- if failures %}
<table id=failures><thead><tr><th>reason</th><th class=num>count</th><th class=num>transient (retried next build)</th><th>examples</th></tr></thead><tbody>
{%- for g in failures %}
<tr class=failed><td><span class="badge failed">{{ g.reason }}</span></td><td class=num>{{ g.count }}</td>
<td class=num>{{ g.transient }}</td><td><details><summary>{% if g.count > g.examples|length %}first {{ g.examples|length }} of {{ g.count }}{% else %}{{ g.count }} shape{{ 's' if g.count != 1 }}{% endif %}</summary>
<ul class=ex>{% for e in g.examples %}<li><code>{{ e.key }}</code> {{ e.message }}</li>{% endfor %}</ul></details></td></tr>
{%- endfor %}
</tbody></table>
{%- else %}<p>None.</p>{% endif %}
{%- if low %}
<h2>Low quality ({{ n_low }})</h2>
<table id=lowq><thead><tr><th>check failed</th><th class=num>count</th><th>examples</th></tr></thead><tbody>
{%- for g in low %}
<tr class=low><td><code>{{ g.check }}</code></td><td class=num>{{ g.count }}</td><td><details><summary>{% if g.count > g.examples|length %}first {{ g.examples|length }} of {{ g.count }}{% else %}{{ g.count }} shape{{ 's' if g.count != 1 }}{% endif %}</summary>
<ul class=ex>{% for e in g.examples %}<li><code>{{ e.key }}</code> {{ e.message }}</li>{% endfor %}</ul></details></td></tr>
{%- endfor %}
</tbody></table>
{%- endif %}

<h2>Shapes ({{ n_shapes }})</h2>
<div class=controls><input type=search id=q placeholder="filter: synset/name, split, status, reason" aria-label=filter>
<select id=stf aria-label="status"><option value="">all statuses</option><option value=done>done</option>
<option value=low>low quality</option><option value=failed>failed</option><option value=stale>stale</option><option value=pending>pending</option><option value=skipped>skipped (no mesh)</option></select>
<select id=size aria-label="rows per page">{% for n in (50, 100, 250, 1000) %}<option{% if n == page_size %} selected{% endif %}>{{ n }}</option>{% endfor %}</select>
<button id=first>&laquo;</button><button id=prev>&lsaquo; prev</button><button id=next>next &rsaquo;</button><button id=last>&raquo;</button>
<label><input type=checkbox id=big> large thumbnails</label>
<span id=pageinfo class=muted>rows 1&ndash;{{ first_rows|length }} of {{ n_shapes }} (sorting, filtering and other pages need JavaScript)</span></div>
<div class=scroll><table id=shapes><thead><tr><th data-col=0>shape</th><th>preview</th><th data-col=2>split</th><th data-col=3>status</th>
{%- for k, hd in metric_heads %}<th class=num data-col="{{ loop.index0 + 4 }}">{{ hd }}</th>{% endfor -%}
<th data-col="{{ computed_col }}">computed</th><th data-col="{{ note_col }}">note</th></tr></thead><tbody>
{%- for r in first_rows %}
<tr class="{{ r.status }}"><td>{% if r.synset %}{{ r.synset }}/{% endif %}<b>{{ r.model_id }}</b></td>
<td>{% if r.preview %}<a href="{{ r.preview }}"><img class=thumb loading=lazy src="{{ r.preview }}" alt=preview></a>{% endif %}</td><td>{{ r.split }}</td>
<td>{% if r.status == 'low' %}<span class="badge done">done</span> <span class="badge low">low quality</span>{% else %}<span class="badge {{ r.status }}">{{ r.status }}</span>{% endif %}</td>
{%- for v in r.cells %}<td class=num>{{ v }}</td>{% endfor -%}
<td>{{ r.computed }}</td><td class=note title="{{ r.note }}">{{ r.note }}</td></tr>
{%- endfor %}
</tbody></table></div>
<div class=muted>Previews: ground truth (top row) vs the fit (bottom row); columns layer-1 colour, layer-1 normals, layer-2 colour, layer-2 normals (one held-out view).</div>
<script type="application/json" id=status-data>{{ counts_json }}</script>
<script type="application/json" id=shape-data>{{ rows_json }}</script>
<script>{{ js }}</script>
</body></html>
"""

_ENV = jinja2.Environment(autoescape=True, undefined=jinja2.ChainableUndefined,
                          trim_blocks=False, lstrip_blocks=False)
_TPL = _ENV.from_string(_TEMPLATE)


def _gate_text(q: dict | None) -> str:
    g = mf.QualityGate.from_dict(q)
    return ", ".join([f"{k}>={v:g}" for k, v in g.minimum.items()]
                     + [f"{k}<={v:g}" for k, v in g.maximum.items()]) or "none"


def _note(st) -> str:
    s = _status(st)
    if s == "skipped":
        return f"no mesh: {_one_line(_get(st, 'message'), 160)}"
    if s == "failed":
        return f"{_get(st, 'reason') or 'unknown'}: {_one_line(_get(st, 'message'), 160)}"
    if s == "done" and _get(st, "low_quality"):
        return "; ".join(map(str, _get(st, "quality_issues") or []))
    if s == "stale":
        return str(_get(st, "reason") or "")
    return ""


def render_report(out: str | Path, status: dict, info: dict | None = None) -> str:
    """The report's HTML. status: tetrapipe.pipeline.manifest.summarize() output; info: build.json."""
    out = Path(out)
    info = info or {}
    summary = info.get("summary") or {}
    shapes = status.get("shapes", [])
    gate = mf.QualityGate.from_dict(info.get("quality"))
    when = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")

    cards = [("done", status.get("done", 0), "done"), ("low", status.get("low_quality", 0), "low quality"),
             ("failed", status.get("failed", 0), "failed"), ("stale", status.get("stale", 0), "stale"),
             ("", status.get("pending", 0), "pending")]
    if status.get("skipped_no_mesh"):
        cards.append(("", status["skipped_no_mesh"], "skipped (no mesh)"))
    if summary:
        cards += [("", summary.get("fitted", 0), "fitted this run"),
                  ("", summary.get("skipped", 0), "skipped (done)"),
                  *([("", summary["rescored"], "re-scored (no refit)")]
                    if summary.get("rescored") else []),
                  ("", f"{summary.get('seconds', 0):.0f} s", "this run's time")]

    # one compact array per record; the preview URL only where the file exists
    metric_keys = [k for k, _, _, _ in COLUMNS]
    rows = []
    out_s = str(out)
    for st in shapes:
        synset, model_id = _get(st, "synset") or "", _get(st, "model_id")
        s = _row_status(st)
        m = _get(st, "metrics") or {}
        scored = s in ("done", "low", "stale")
        # mf.record_folder(out, synset, model_id) / PREVIEW_NAME, without pathlib's cost
        rel = (synset, model_id, PREVIEW_NAME) if synset else (model_id, PREVIEW_NAME)
        preview = (rel_url("/".join(rel)) if s != "pending" and os.path.isfile(os.path.join(out_s, *rel))
                   else None)
        rows.append([synset, model_id, _get(st, "split") or "",
                     ROW_STATUSES.index(s) if s in ROW_STATUSES else ROW_STATUSES.index("pending"),
                     *[_compact(m.get(k)) if scored else None for k in metric_keys],
                     _compact((m.get("oracle") or {}).get("fscore_h")) if scored else None,
                     (round(_get(st, "fit_seconds"), 1) if scored and _finite(_get(st, "fit_seconds"))
                      else None),
                     (_get(st, "computed_at") or "")[:19] or None, preview, _note(st) or None])
    decimals = [int(f.split(".")[1][0]) for _, _, f, _ in COLUMNS] + [3, 1]
    first_rows = []
    for r in rows[:PAGE_SIZE]:
        s = ROW_STATUSES[r[3]]
        show = s in ("done", "low", "stale")
        first_rows.append({"synset": r[0], "model_id": r[1], "split": r[2], "status": s,
                           "cells": [f"{v:.{d}f}" if show and v is not None else ""
                                     for v, d in zip(r[4:4 + len(decimals)], decimals)],
                           "computed": (r[-3] or "")[:16].replace("T", " "), "preview": r[-2], "note": r[-1] or ""})

    done = [st for st in shapes if _get(st, "status") == "done"]
    hists = []
    for k in HIST_METRICS:
        h = histogram([(_get(st, "metrics") or {}).get(k) for st in done])
        if h:
            hists.append(_hist_svg(k, h, gate))

    counts = {k: status.get(k) for k in ("done", "failed", "stale", "pending", "low_quality",
                                         "skipped_no_mesh")}
    return _TPL.render(
        name=out.name, info={k: ("" if info.get(k) is None else info.get(k))
                         for k in ("source", "preset", "resolution", "config_hash")},
        grid_hash=str(info.get("grid_hash", ""))[:12], gate=_gate_text(info.get("quality")), when=when,
        css=Markup(_CSS), js=Markup(_JS), cards=cards,
        synsets=synset_summary(shapes), synset_metrics=SYNSET_METRICS, heads=_HEAD, fmt=_fmt,
        hists=hists, failures=_failure_groups(shapes), n_failed=sum(_status(st) == "failed" for st in shapes),
        low=_low_groups(shapes), n_low=sum(bool(_get(st, "low_quality")) for st in done),
        n_shapes=len(shapes), page_size=PAGE_SIZE, first_rows=first_rows,
        metric_heads=[(k, h) for k, h, _, _ in COLUMNS] + [("oracle_fscore_h", "oracle F@h"),
                                                          ("fit_seconds", "fit s")],
        note_col=ROW_FIELDS.index("note"), computed_col=ROW_FIELDS.index("computed_at"),
        counts_json=script_json(counts),
        rows_json=script_json({"fields": ROW_FIELDS, "statuses": ROW_STATUSES,
                               "decimals": decimals, "rows": rows}),
    ) + "\n"


def write_report(out: str | Path, status: dict, info: dict | None = None) -> Path:
    """Write OUT/report.html atomically; returns its path."""
    path = Path(out) / "report.html"
    atomic.write_text(path, render_report(out, status, info))
    return path
