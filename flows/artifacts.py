"""Prefect artifacts as a view of a run: creating one must never fail the run."""
from __future__ import annotations

from prefect import get_run_logger


def safe_artifact(fn, *args, **kw):
    """`fn(*args, **kw)` (a prefect.artifacts create/update call) or None, with a logged
    warning, when the API call fails: losing a progress bar is no reason to lose a build."""
    try:
        return fn(*args, **kw)
    except Exception as exc:   # pragma: no cover - depends on the API server
        get_run_logger().warning(f"artifact not written: {exc}")
        return None


#: characters with a meaning in (GitHub-flavoured) markdown, backslash-escaped in text
_MD_SPECIAL = set("\\`*_{}[]()#+-.!|~:")


def md_escape(text) -> str:
    """`text` as literal markdown text on one line: markdown punctuation backslash-escaped
    (no links, emphasis, headings or table cells can come from it), `<`, `>` and `&` as HTML
    entities (no raw HTML), newlines and other control characters as spaces."""
    out = []
    for ch in "" if text is None else str(text):
        if ch in _MD_SPECIAL:
            out.append("\\" + ch)
        elif ch in "<>&":
            out.append({"<": "&lt;", ">": "&gt;", "&": "&amp;"}[ch])
        elif ch < " " or ch == "\x7f":
            out.append(" ")
        else:
            out.append(ch)
    return "".join(out)


def md_code(text) -> str:
    """`text` as one inline code span (rendered literally: no links, no HTML), fenced by more
    backticks than any run inside it. Not for table cells (use md_escape there)."""
    s = "".join(" " if (ch < " " or ch == "\x7f") else ch for ch in ("" if text is None else str(text)))
    longest = run = 0
    for ch in s:
        run = run + 1 if ch == "`" else 0
        longest = max(longest, run)
    fence = "`" * (longest + 1)
    pad = " " if s.startswith("`") or s.endswith("`") or not s.strip() else ""
    return f"{fence}{pad}{s}{pad}{fence}"
