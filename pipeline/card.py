"""The dataset card (README.md) that `consolidate` and `export` write beside the data.

One markdown page a reader of the folder alone can trust: what the arrays are, where the meshes
came from and under which terms (ShapeNet's terms of use for ShapeNet-derived data), how it was
built (the command, reconstructed from build.json, and the config and grid hashes), what it
holds (counts per split and synset) and how good it is (the quality gate, what it left out,
metric quantiles of what is in). `dataset_card` only formats; the callers gather the facts.
"""
from __future__ import annotations

import shlex
from pathlib import Path

import numpy as np

from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline.shapenet import SYNSETS

CARD_NAME = "README.md"
SHAPENET_TERMS_URL = "https://shapenet.org/terms"
#: Metrics summarised on the card (higher is better for F-scores and PSNR).
CARD_METRICS = ("chamfer_l1", "fscore_h", "fscore_half_h", "color_psnr", "normal_consistency")

SHAPENET_TERMS = (
    "The records' synset ids are ShapeNetCore's. Data derived from ShapeNet models (these fits "
    "of their meshes and textures) is subject to ShapeNet's terms of use "
    f"({SHAPENET_TERMS_URL}), which every user accepted to download ShapeNet. In short, and "
    "the terms themselves govern: use for non-commercial research and educational purposes "
    "only; access may be given to research colleagues only if they first agree to the same "
    "terms; the providers make no warranty and each user is responsible for their use; "
    "publications using it cite ShapeNet (Chang et al., 2015, arXiv:1512.03012). Share this "
    "folder only under those terms.")
OTHER_TERMS = (
    "The source meshes are not ShapeNet's (or not all of them): their own licences apply to "
    "this derived data, and tetrapipe does not record them. State them here before sharing.")


def build_command(info: dict | None) -> str:
    """The command that made OUT, reconstructed from its build.json (build or import)."""
    info = info or {}
    q = lambda v: shlex.quote(str(v))
    if info.get("preset") == "import-td":
        imp = info.get("imported") or {}
        grid = (info.get("grid") or {}).get("origin") or "GRID"
        cmd = f"tetrapipe import {q(info.get('source', 'SRC'))} {q(info.get('out', 'OUT'))} " \
              f"--format td --grid {q(grid)}"
        return cmd + (f" --meshes {q(imp['meshes'])}" if imp.get("meshes") else "")
    parts = ["tetrapipe", "build", q(info.get("source", "SOURCE")), q(info.get("out", "OUT")),
             "--preset", q(info.get("preset", "?"))]
    overrides = info.get("overrides") or {}
    if "resolution" in overrides:
        parts += ["--resolution", str(overrides["resolution"])]
    if info.get("synsets"):
        parts += ["--synsets", q(",".join(info["synsets"]))]
    for key, opt in (("split_csv", "--split-csv"), ("split", "--split"), ("limit", "--limit")):
        if info.get(key) not in (None, ""):
            parts += [opt, q(info[key])]
    grid = info.get("grid") or {}
    if grid.get("origin"):
        parts += ["--grid", q(grid["origin"])]
    elif grid.get("source") == "a15-quartet":
        parts += ["--boundary", "quartet"]
    quality = info.get("quality") or {}
    for name, v in sorted((quality.get("minimum") or {}).items()):
        if (name, v) != ("fscore_h", 0.9):
            parts += ["--quality", q(f"{name}>={v}")]
    for name, v in sorted((quality.get("maximum") or {}).items()):
        parts += ["--quality", q(f"{name}<={v}")]
    return " ".join(parts)


def _quantiles(values: list[float]) -> str:
    a = np.asarray([v for v in values if isinstance(v, (int, float)) and np.isfinite(v)], float)
    if not len(a):
        return "-"
    p10, p50, p90 = np.percentile(a, [10, 50, 90])
    return f"{p50:.4g} ({p10:.4g} - {p90:.4g}), n={len(a)}"


def dataset_card(*, title: str, written_by: str, command: str | None, info: dict | None,
                 layout: list[str], counts: dict[str, dict[str, int]], metrics: list[dict],
                 left_out: dict[str, int], grid: dict, notes: list[str] | None = None,
                 version: str = "unknown", created_at: str | None = None) -> str:
    """The card's markdown. counts: {split: {synset: n}}; metrics: the included records'
    metrics dicts; left_out: {reason: n} (low quality, failed, ...); grid: resolution,
    num_vertices, hash, source; layout: lines describing the files."""
    info = info or {}
    synsets = sorted({s for per in counts.values() for s in per})
    shapenet = bool(synsets) and all(s in SYNSETS for s in synsets)
    total = sum(n for per in counts.values() for n in per.values())
    named = ", ".join(f"{s} ({SYNSETS.get(s, 'not a ShapeNet synset')})" for s in synsets)
    lines = [f"# {title}", "",
             f"Written by `{written_by}` (tetrapipe {version}) on {created_at or mf.now_iso()}: "
             f"{total} shapes, per-vertex sdf, deformation and colour on the A15 tetrahedral grid "
             f"(R={grid.get('resolution')}, {grid.get('num_vertices')} vertices), fitted from "
             f"meshes.", "", "## Source and licence", "",
             f"- Source tree: `{mf.printable(str(info.get('source', 'unknown')))}`",
             f"- Synsets: {named or 'none'}",
             "", SHAPENET_TERMS if shapenet else OTHER_TERMS, "",
             "## How it was built", "",
             "```bash", build_command(info), *([command] if command else []), "```", "",
             f"- Preset `{info.get('preset', '?')}`, config hash `{info.get('config_hash', '?')}`",
             f"- Grid hash `{grid.get('hash', '?')}` (source `{grid.get('source', '?')}`, "
             f"R={grid.get('resolution')}, {grid.get('num_vertices')} vertices)",
             f"- Build state `{info.get('state', '?')}`, started {info.get('started_at', '?')}, "
             f"finished {info.get('finished_at', '?')}", "",
             "## Contents", "", "| split | " + " | ".join(synsets) + " | total |",
             "|---|" + "---|" * (len(synsets) + 1)]
    for split in sorted(counts):
        per = counts[split]
        lines.append(f"| {split} | " + " | ".join(str(per.get(s, 0)) for s in synsets)
                     + f" | {sum(per.values())} |")
    gate = info.get("quality") or {}
    lines += ["", "## Quality", "",
              f"- Gate: minimum {gate.get('minimum', {'fscore_h': 0.9})}, maximum "
              f"{gate.get('maximum', {})} (a done record failing one is `low_quality`)",
              "- Left out: " + (", ".join(f"{n} {why}" for why, n in left_out.items() if n)
                                or "nothing")]
    for name in CARD_METRICS:
        vals = [m.get(name) for m in metrics if isinstance(m, dict)]
        if any(isinstance(v, (int, float)) for v in vals):
            lines.append(f"- {name}: median (p10 - p90) {_quantiles(vals)}")
    lines += ["", "## Files", "", *[f"- {x}" for x in layout]]
    if notes:
        lines += ["", "## Notes", "", *[f"- {x}" for x in notes]]
    lines += ["", "## Citation", "",
              "TetraDiffusion: Kalischek, Peters, Wegner, Schindler, arXiv:2211.13220. "
              + ("ShapeNet: Chang et al., arXiv:1512.03012." if shapenet else ""), ""]
    return "\n".join(lines)


def write_card(path: str | Path, text: str) -> Path:
    """The card, atomically."""
    from tetrapipe.pipeline import atomic

    atomic.write_text(path, text)
    return Path(path)


__all__ = ["CARD_NAME", "SHAPENET_TERMS", "build_command", "dataset_card", "write_card"]
