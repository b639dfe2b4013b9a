"""The `evaluate` Prefect flow: 1-NNA, MMD and COV (CD and EMD) of sampled meshes vs references.

SAMPLES is a folder of meshes (what `tetrapipe sample` writes: one mesh per stem, PLY
preferred over GLB, SUFFIX_PREFERENCE); REFERENCE is a built dataset folder (its done
records' mesh.ply, the fitted meshes, in the same normalised frame as the samples) or a
folder of meshes. Each mesh becomes a 2048-point area-weighted cloud
(tetrapipe.pipeline.metrics.sample_point_cloud, seeded per mesh), and tetrapipe.pipeline.metrics.evaluate_sets
computes the scores; its "emd" entry states whether EMD was exact (linear assignment on
every pair) or on point subsets. Clouds stay in the dataset's frame (no per-cloud
rescaling). Meshes without faces (a sample whose SDF never changes sign) cannot be sampled:
they are left out and listed.

`evaluate_folders` is the plain function (no Prefect); the flow adds artifacts.
"""
from __future__ import annotations

from pathlib import Path

from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact, create_table_artifact

from tetrapipe.pipeline import manifest as mf
from tetrapipe.pipeline import store
from tetrapipe.pipeline.dataset import select_records
from tetrapipe.pipeline.errors import ShapeError
from tetrapipe.pipeline.formats import MESH_SUFFIXES
from tetrapipe.pipeline.meshio import read_mesh
from tetrapipe.pipeline.metrics import EMD_MAX_PAIRS, evaluate_sets, sample_point_cloud

FLOW_NAME = "evaluate"
#: which file of a stem is read when one stem has several (all of MESH_SUFFIXES): the PLY
#: first, since `tetrapipe sample` writes STEM.ply and STEM.glb of the same mesh and the PLY
#: is the plain copy (one mesh, no scene graph); other ties follow tetrapipe.pipeline.formats' order
SUFFIX_PREFERENCE = (".ply",) + tuple(s for s in MESH_SUFFIXES if s != ".ply")


def mesh_files(folder: str | Path) -> list[Path]:
    """Meshes under `folder` (recursive, hidden folders skipped), one per path stem, sorted.

    A build output (it has a manifest) gives its done, non-low-quality records' mesh.ply.
    Raises FileNotFoundError when `folder` is missing or holds no mesh.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder} is not a folder")
    if (folder / mf.MANIFEST_NAME).is_file():
        chosen, _ = select_records(folder)
        files = [s.folder / store.MESH_NAME for s in chosen if (s.folder / store.MESH_NAME).is_file()]
    else:
        rank = {s: i for i, s in enumerate(SUFFIX_PREFERENCE)}
        best: dict[Path, Path] = {}
        for p in folder.rglob("*"):
            rel = p.relative_to(folder)
            if (p.suffix.lower() not in rank or not p.is_file()
                    or any(part.startswith(".") for part in rel.parts)):
                continue
            stem = p.with_suffix("")
            if stem not in best or rank[p.suffix.lower()] < rank[best[stem].suffix.lower()]:
                best[stem] = p
        files = sorted(best.values())
    if not files:
        raise FileNotFoundError(f"no meshes in {folder}")
    return files


def point_clouds(files: list[Path], n_points: int = 2048, seed: int = 0
                 ) -> tuple[list, list[Path], list[dict]]:
    """(clouds (n_points, 3) of the meshes that have area, their files, skipped [{path, reason}]).

    Mesh k's cloud uses seed + k. Unreadable files raise ShapeError naming the file."""
    clouds, used, skipped = [], [], []
    for k, p in enumerate(files):
        v, f = read_mesh(p)
        try:
            clouds.append(sample_point_cloud(v, f, n_points, seed + k, path=p))
        except ShapeError as exc:
            if exc.reason not in ("no_faces", "degenerate"):
                raise
            skipped.append({"path": str(p), "reason": exc.reason})
            continue
        used.append(p)
    return clouds, used, skipped


def evaluate_folders(samples: str | Path, reference: str | Path, n_points: int = 2048,
                     emd_max_pairs: int | None = None, seed: int = 0) -> dict:
    """Metrics of the SAMPLES meshes against the REFERENCE meshes (module docstring).

    Returns tetrapipe.pipeline.metrics.evaluate_sets' dict plus "samples_dir", "reference_dir",
    "sample_files", "reference_files", "skipped_samples", "skipped_references".
    emd_max_pairs: None = tetrapipe.pipeline.metrics' default budget.
    """
    s_clouds, s_used, s_skip = point_clouds(mesh_files(samples), n_points, seed)
    # references draw from another seed range: a mesh in both sets gives two independent clouds
    r_clouds, r_used, r_skip = point_clouds(mesh_files(reference), n_points, seed + 100_003)
    if not s_clouds or not r_clouds:
        raise ValueError(f"nothing to evaluate: {len(s_clouds)} sample and {len(r_clouds)} "
                         f"reference meshes with faces")
    doc = evaluate_sets(s_clouds, r_clouds, n_points=n_points,
                        emd_max_pairs=EMD_MAX_PAIRS if emd_max_pairs is None else emd_max_pairs,
                        seed=seed)
    doc.update(samples_dir=str(samples), reference_dir=str(reference),
               sample_files=[str(p) for p in s_used], reference_files=[str(p) for p in r_used],
               skipped_samples=s_skip, skipped_references=r_skip)
    return doc


def format_metrics(doc: dict) -> str:
    """Human-readable lines: the counts, CD and EMD rows, how EMD was computed."""
    e = doc["emd"]
    lines = [f"{doc['samples']} samples vs {doc['refs']} references, {doc['points']} points per cloud"
             + (f" ({len(doc['skipped_samples'])} empty samples left out)"
                if doc.get("skipped_samples") else ""),
             f"{'':4} {'1-NNA':>8} {'MMD':>10} {'COV':>7}"]
    for name in ("cd", "emd"):
        m = doc[name]
        lines.append(f"{name.upper():4} {m['1-NNA']:8.4f} {m['MMD']:10.6f} {m['COV']:7.3f}")
    lines.append(f"EMD: {e['method']} ({'linear assignment on every pair' if e['method'] == 'exact' else 'on random point subsets'}), "
                 f"{e['points']} points per cloud, {e['pairs']} pairs; CD: PointFlow's "
                 f"(squared distances, both directions summed)")
    return "\n".join(lines)


def _markdown(doc: dict) -> str:
    rows = ["| metric | 1-NNA | MMD | COV |", "|---|---:|---:|---:|"]
    for name in ("cd", "emd"):
        m = doc[name]
        rows.append(f"| {name.upper()} | {m['1-NNA']:.4f} | {m['MMD']:.6f} | {m['COV']:.3f} |")
    e = doc["emd"]
    return "\n".join([f"# Evaluation: `{doc['samples_dir']}` vs `{doc['reference_dir']}`", "",
                      f"{doc['samples']} samples, {doc['refs']} references, {doc['points']} "
                      f"points per cloud; EMD **{e['method']}** ({e['points']} points, "
                      f"{e['pairs']} pairs).", ""] + rows) + "\n"


@flow(name=FLOW_NAME, log_prints=True)
def evaluate(samples: str, reference: str, n_points: int = 2048,
             emd_max_pairs: int | None = None, seed: int = 0) -> dict:
    """`evaluate_folders` as a flow, with a metrics table and a markdown summary artifact."""
    log = get_run_logger()
    doc = evaluate_folders(samples, reference, n_points, emd_max_pairs, seed)
    for line in format_metrics(doc).splitlines():
        log.info(line)
    try:
        create_table_artifact(key="evaluate-metrics", description=f"{samples} vs {reference}",
                              table=[{"metric": n.upper(), **{k: doc[n][k] for k in ("1-NNA", "MMD", "COV")}}
                                     for n in ("cd", "emd")])
        create_markdown_artifact(_markdown(doc), key="evaluate-summary",
                                 description=f"{samples} vs {reference}")
    except Exception as exc:       # pragma: no cover - artifacts are a view; never fail on them
        log.warning(f"artifact not written: {exc}")
    return doc
