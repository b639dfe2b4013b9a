"""The build's Prefect views as plain data: the per-shape metrics table artifact and the
markdown summary artifact (tetrapipe.flows.build._finish creates both from these)."""
from __future__ import annotations

from pathlib import Path

from tetrapipe.flows.artifacts import md_code, md_escape  # names and messages as literal text
from tetrapipe.flows.report import synset_table_markdown
from tetrapipe.pipeline import manifest as mf

#: rows of the per-shape metrics table artifact: beyond this the artifact (one API request,
#: one DB row) holds the failed, stale and low-quality shapes first; report.html has them all
METRICS_TABLE_ROWS = 2000
#: failed shapes listed in the markdown summary (the rest are counted; the report has all)
MARKDOWN_FAILED_ROWS = 50
METRIC_COLUMNS = ("fscore_h", "fscore_half_h", "chamfer_l1", "normal_consistency",
                  "silhouette_iou", "color_psnr")


def metrics_table(states: list[mf.ShapeState], limit: int = METRICS_TABLE_ROWS) -> list[dict]:
    """One row per shape (at most `limit`: those that need a look first): shape, status,
    low_quality, reason, fit_seconds and the METRIC_COLUMNS, rounded."""
    rows = []
    if len(states) > limit:
        states = sorted(states, key=lambda st: (st.status == "done" and not st.low_quality,
                                                st.key))[:limit]
    for st in states:
        row = {"shape": st.key, "status": st.status, "low_quality": st.low_quality,
               "reason": st.reason or "", "fit_seconds": round(st.fit_seconds or 0.0, 2)}
        for c in METRIC_COLUMNS:
            v = st.metrics.get(c)
            row[c] = round(v, 4) if isinstance(v, (int, float)) else None
        rows.append(row)
    return rows


def summary_markdown(summary: dict, states: list[mf.ShapeState], report: Path) -> str:
    """The build summary as markdown: counts, final state, this run, the per-synset table
    and the first MARKDOWN_FAILED_ROWS failed shapes (names and messages escaped)."""
    lines = [f"# Dataset build: {md_escape(summary['out'])}", "",
             f"- source: {md_code(summary['source'])}",
             f"- config: preset {md_code(summary['preset'])}, hash `{summary['config_hash']}`, "
             f"grid R={summary['resolution']} `{summary['grid_hash'][:12]}`",
             f"- shapes: {summary['shapes']} (done {summary['done']}, of which low quality "
             f"{summary['low_quality']}; failed {summary['failed']}; skipped (no mesh) "
             f"{summary.get('skipped_no_mesh', 0)}; stale {summary['stale']}; "
             f"pending {summary['pending']})",
             f"- final state: **{summary.get('state', '?')}** (exit {summary['exit_code']}): "
             f"{md_escape(summary.get('state_message', ''))}",
             f"- this run: fitted {summary['fitted']}, skipped (already done) {summary['skipped']} "
             f"(of which re-scored, no refit: {summary['rescored']}), "
             f"failed {summary['failed_now']}, in {summary['seconds']:.1f} s",
             f"- report: {md_code(report)}", ""]
    lines += ["## Per synset", "", synset_table_markdown(states), ""]
    failed = [st for st in states if st.status == "failed"]
    if failed:
        lines += ["| failed shape | reason | message |", "|---|---|---|"]
        lines += [f"| {md_escape(st.key)} | {md_escape(st.reason)} | "
                  f"{md_escape((st.message or '').splitlines()[0][:120] if st.message else '')} |"
                  for st in failed[:MARKDOWN_FAILED_ROWS]]
        if len(failed) > MARKDOWN_FAILED_ROWS:
            lines += ["", f"... and {len(failed) - MARKDOWN_FAILED_ROWS} more failed shapes "
                          f"(report.html groups them all by reason)"]
    return "\n".join(lines) + "\n"


#: shapes listed in the report artifact's "worst shapes" table
REPORT_WORST_ROWS = 10
_QUALITY_COLUMNS = ("fscore_h", "chamfer_l1", "color_psnr")


def _worst_first(st: mf.ShapeState) -> tuple:
    f = st.metrics.get("fscore_h")
    return (st.status == "done", not st.low_quality,
            f if isinstance(f, (int, float)) else 2.0, st.key)


def report_markdown(summary: dict, states: list[mf.ShapeState], report: Path,
                    link: str | None = None, label: str | None = None) -> str:
    """The report artifact: what report.html says first, readable in Prefect's UI without the
    file: counts and final state, the quality of the done shapes (median and worst of
    _QUALITY_COLUMNS), the REPORT_WORST_ROWS worst shapes (failed, then low quality, then by
    fscore_h), and a link to report.html where `link` is known (else its path)."""
    done = [st for st in states if st.status == "done"]
    where = (f"[report.html]({link})" if link else
             f"report.html at {md_code(report)} (set TETRAPIPE_REPORT_URL to link it here)")
    lines = [f"# Dataset report: {md_escape(label or summary['out'])}", "", f"- {where}",
             f"- shapes {summary['shapes']}: done {summary['done']} (low quality "
             f"{summary['low_quality']}), failed {summary['failed']}, stale {summary['stale']}, "
             f"pending {summary['pending']}; final state **{summary.get('state', '?')}**",
             f"- preset {md_code(summary['preset'])}, R={summary['resolution']}", ""]
    if done:
        lines += ["| metric (done shapes) | median | worst |", "|---|---|---|"]
        for c in _QUALITY_COLUMNS:
            vals = sorted(v for st in done if isinstance(v := st.metrics.get(c), (int, float)))
            if vals:
                worst = vals[-1] if c == "chamfer_l1" else vals[0]
                lines.append(f"| {c} | {vals[len(vals) // 2]:.4g} | {worst:.4g} |")
        lines.append("")
    worst = sorted(states, key=_worst_first)[:REPORT_WORST_ROWS]
    if worst:
        lines += ["## Worst shapes", "", "| shape | status | " + " | ".join(_QUALITY_COLUMNS)
                  + " | reason |", "|---" * (3 + len(_QUALITY_COLUMNS)) + "|"]
        for st in worst:
            vals = [st.metrics.get(c) for c in _QUALITY_COLUMNS]
            cells = [f"{v:.4g}" if isinstance(v, (int, float)) else "-" for v in vals]
            status = "low quality" if st.status == "done" and st.low_quality else st.status
            lines.append(f"| {md_escape(st.key)} | {status} | " + " | ".join(cells)
                         + f" | {md_escape(st.reason or '')} |")
    return "\n".join(lines) + "\n"
