"""Prefect artifacts as a view of a run: creating one must never fail the run."""
from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path
from urllib.parse import quote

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


# ------------------------------------------------------------------ naming a build's views
#: env: the base URL under which the datasets' folders are served (e.g. by a web server over
#: the shared data root); the report artifact links `<base>/<OUT relative to the root>/report.html`
REPORT_URL_ENV = "TETRAPIPE_REPORT_URL"
#: env: the folder that REPORT_URL_ENV serves (default: OUT's parent folder)
REPORT_ROOT_ENV = "TETRAPIPE_REPORT_ROOT"
_KEY_SLUG_MAX = 40


def dataset_label(out) -> str:
    """A dataset's short human name: the last two components of OUT's absolute path
    ("demo-out/dataset"), the name runs, tags and artifact descriptions carry."""
    parts = Path(os.path.abspath(out)).parts[1:]
    return "/".join(parts[-2:]) or "/"


def artifact_key(kind: str, out) -> str:
    """Prefect artifact key of a build view ("progress", "metrics", ...) of the dataset in OUT:
    `build-<kind>-<slug of dataset_label>-<8 hex of sha256(OUT's real path)>`. One key history
    per dataset; two datasets of the same name in other places get other keys. Keys hold
    lowercase letters, digits and dashes only (Prefect's rule)."""
    real = os.path.realpath(out)        # a symlink to the dataset is the same dataset
    slug = re.sub(r"[^a-z0-9]+", "-", dataset_label(real).lower()).strip("-")[:_KEY_SLUG_MAX]
    digest = hashlib.sha256(real.encode()).hexdigest()[:8]
    return "-".join(p for p in ("build", kind, slug.strip("-"), digest) if p)


def report_link(out, name: str = "report.html", env=None) -> str | None:
    """URL of OUT's report where REPORT_URL_ENV is set (OUT relative to REPORT_ROOT_ENV, else
    to OUT's parent, percent-encoded), else None. OUT outside the root: None (the caller shows
    the path)."""
    env = os.environ if env is None else env
    base = (env.get(REPORT_URL_ENV) or "").strip()
    if not base:
        return None
    real = Path(os.path.realpath(out))
    root = Path(os.path.realpath(env.get(REPORT_ROOT_ENV) or real.parent))
    try:
        rel = real.relative_to(root)
    except ValueError:
        return None
    return base.rstrip("/") + "/" + quote((rel / name).as_posix())
