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
