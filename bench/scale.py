"""ShapeNet-scale bookkeeping: build, rerun, one-file change, status, report, consolidate at N shapes.

    .venv/bin/python bench/scale.py N [--work DIR] [--real] [--resolution 16] [--workers 2]
        [--no-consolidate] [--keep] [--shapes-per-task K] [--note TEXT]

Writes a generated ShapeNet-v2 tree of N small meshes under WORK/src: five synsets, every
fifth model textured (its own 8x8 PNG through an MTL), 1% broken (half garbage OBJ files,
half model folders without a mesh). Then, timing each step as a subprocess of the installed
CLI (wall time; peak RSS of the CLI process and of its whole process tree, the temporary
Prefect server included, sampled every 0.1 s):

1. first build: with --real, `tetrapipe build --preset oracle --resolution R --workers W`
   fits every shape; without it the done records are synthesised directly in the build's
   format (keys from the real source hashes, config and grid, random but valid arrays,
   metrics at the current version, no mesh.ply / preview.png) and the first build is the
   cold check: every source file hashed and every sample.npz validated in full, as a rerun
   cost before the stat cache;
2. no-op rerun (warm stat cache: one stat per file, nothing read);
3. `touch` of one texture (that file re-hashed, nothing refitted);
4. one changed byte in one mesh (exactly that shape refitted);
5. `tetrapipe status OUT --json`, twice (the second finds every classification memoised);
6. `tetrapipe consolidate OUT`.
`--resolution 128` (synthesised) gives records of the paper's size (277,794 vertices, several
MB each) to measure a rerun's per-record cost there; --no-consolidate skips step 6.
One JSON line per run is appended to bench/results/scale.jsonl and printed as a table, with
each build's task-run count, the Prefect database's size and, for --real, the first build's
task runs per second.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from machine import cpu_name  # bench/machine.py

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "tetrapipe.flows.cli"]
SYNSETS = ("02691156", "02958343", "03001627", "03790512", "04379243")


def _png(seed: int) -> bytes:
    import io

    from PIL import Image

    rng = np.random.default_rng(seed)
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _box_obj(i: int, textured: bool) -> str:
    rng = np.random.default_rng(i)
    lo, hi = -rng.uniform(0.2, 1.0, 3), rng.uniform(0.2, 1.0, 3)
    c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    lines = [f"# scale-bench box {i}"]
    if textured:
        lines += ["mtllib model_normalized.mtl", "usemtl m"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in c]
    if textured:
        lines += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1"]
    for a, b, cc, d in quads:
        if textured:
            lines += [f"f {a + 1}/1 {b + 1}/2 {cc + 1}/3", f"f {a + 1}/1 {cc + 1}/3 {d + 1}/4"]
        else:
            lines += [f"f {a + 1} {b + 1} {cc + 1}", f"f {a + 1} {cc + 1} {d + 1}"]
    return "\n".join(lines) + "\n"


def _write_model(args) -> None:
    root, i = args
    synset = SYNSETS[i % len(SYNSETS)]
    folder = Path(root) / synset / f"m{i:06d}" / "models"
    folder.mkdir(parents=True, exist_ok=True)
    if i % 100 == 37:                     # 1% broken: garbage, or no mesh at all
        if i % 200 == 37:
            (folder / "model_normalized.obj").write_bytes(b"\x00garbage " * 8)
        return
    textured = i % 5 == 0
    (folder / "model_normalized.obj").write_text(_box_obj(i, textured))
    if textured:
        (folder / "model_normalized.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd ../images/texture0.png\n")
        (folder.parent / "images").mkdir(exist_ok=True)
        (folder.parent / "images" / "texture0.png").write_bytes(_png(i))


def make_tree(root: Path, n: int) -> None:
    with ProcessPoolExecutor(2) as ex:
        list(ex.map(_write_model, [(str(root), i) for i in range(n)], chunksize=500))


def _backdate(root: Path, seconds: float = 60.0) -> None:
    t = time.time() - seconds
    for dirpath, _, files in os.walk(root):
        for f in files:
            os.utime(os.path.join(dirpath, f), (t, t))


# ------------------------------------------------------------------------ synthetic records
_CTX: dict = {}


def _synth_init(resolution: int) -> None:
    from tetrapipe.fitting.config import FitConfig
    from tetrapipe.pipeline.grid import grid_meta, make_grid

    cfg = FitConfig.oracle(resolution=resolution)
    grid = make_grid(resolution)
    _CTX.update(cfg=cfg, grid=grid, rec_grid=grid, gmeta=grid_meta(grid))


def _synth_one(args) -> str | None:
    from tetrapipe.pipeline import manifest as mf
    from tetrapipe.pipeline import store
    from tetrapipe.pipeline.surface_metrics import METRICS_VERSION

    out, synset, model_id, mesh = args
    cfg, grid, rec_grid = _CTX["cfg"], _CTX["grid"], _CTX["rec_grid"]
    mesh = Path(mesh)
    files = [mesh]
    if (mesh.parent / "model_normalized.mtl").is_file():
        files += [mesh.parent / "model_normalized.mtl", mesh.parents[1] / "images" / "texture0.png"]
    hashes = {str(f): hashlib.sha256(f.read_bytes()).hexdigest() for f in files}
    n = rec_grid.num_vertices
    rng = np.random.default_rng(int(hashlib.sha256(model_id.encode()).hexdigest()[:8], 16))
    v = rec_grid.vertices
    sdf = np.where(np.linalg.norm(v, axis=1) < rng.uniform(0.3, 0.8), -1.0, 1.0).astype(np.float32)
    deform = np.zeros((n, 3), np.float32)
    near = rng.random(n) < 0.1
    deform[near] = rng.uniform(-1, 1, (int(near.sum()), 3))
    color = np.clip(0.5 + 0.3 * v + rng.normal(0, 0.02, (n, 3)), 0, 1).astype(np.float32)
    metrics = {"chamfer_l1": float(rng.uniform(0.004, 0.03)), "fscore_h": float(rng.uniform(0.85, 1.0)),
               "fscore_half_h": float(rng.uniform(0.6, 1.0)), "color_psnr": float(rng.uniform(12, 30)),
               "normal_consistency": float(rng.uniform(0.8, 0.99))}
    meta = {"source": str(mesh), "source_files": hashes, "grid": _CTX["gmeta"],
            "config": cfg.to_dict(), "config_hash": cfg.hash(),
            "key": store.record_key(hashes, cfg.hash(), grid.hash),
            "metrics": {**metrics, "oracle": metrics}, "metrics_version": METRICS_VERSION,
            "timings": {"total_s": 1.0}, "warnings": [], "synthesised": True}
    store.write_record(mf.record_folder(out, synset, model_id), sdf=sdf, deform=deform,
                       color=color, meta=meta)
    return model_id


def synthesise(src: Path, out: Path, resolution: int) -> int:
    from tetrapipe.pipeline.shapenet import discover

    recs = [r for r in discover(src) if r.path is not None and r.path.stat().st_size > 100]
    jobs = [(str(out), r.synset, r.model_id, str(r.path)) for r in recs]
    with ProcessPoolExecutor(2, initializer=_synth_init,
                             initargs=(resolution,)) as ex:
        done = sum(1 for _ in ex.map(_synth_one, jobs, chunksize=64))
    # the folder is a build output (as an earlier build would have left it): the build
    # refuses a non-empty OUT without build.json, and rewrites this one when it runs
    from tetrapipe.pipeline import manifest as mf

    mf.write_build_info(out, {"source": str(Path(src).resolve()), "out": str(out),
                              "resolution": resolution, "state": "finished",
                              "synthesised": True, "finished_at": mf.now_iso()})
    # the synthesised key must be the one the build computes: check a few against ingest
    from tetrapipe.pipeline.ingest import load_shape

    for r in recs[:10]:
        got = load_shape(r.path).file_hashes()
        want = json.loads((out / r.synset / r.model_id / "meta.json").read_text())["source_files"]
        if {os.path.realpath(k): v for k, v in got.items()} != \
                {os.path.realpath(k): v for k, v in want.items()}:
            raise SystemExit(f"synthesised source files differ from ingest's for {r.path}: "
                             f"{sorted(got)} vs {sorted(want)}")
    return done


# ------------------------------------------------------------------------ measuring
def _tree_rss(pid: int) -> tuple[int, int]:
    """(RSS of pid, RSS of pid and all its descendants) in bytes."""
    try:
        import psutil

        p = psutil.Process(pid)
        own = p.memory_info().rss
        return own, own + sum(c.memory_info().rss for c in p.children(recursive=True))
    except Exception:  # noqa: BLE001 - gone, or no psutil
        return 0, 0


def timed(cmd: list[str], env: dict | None = None) -> dict:
    """Run cmd; wall seconds, exit code, peak RSS (MB) of the process and of its tree."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=env, cwd=ROOT)
    peak = [0, 0]

    def watch():
        while p.poll() is None:
            own, tree = _tree_rss(p.pid)
            peak[0], peak[1] = max(peak[0], own), max(peak[1], tree)
            time.sleep(0.1)

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    out, err = p.communicate()
    th.join()
    return {"seconds": round(time.perf_counter() - t0, 2), "rc": p.returncode,
            "rss_mb": round(peak[0] / 2**20), "tree_rss_mb": round(peak[1] / 2**20),
            "stdout": out, "stderr": err[-3000:]}


def build_cmd(src: Path, out: Path, a) -> list[str]:
    return [*CLI, "build", str(src), str(out), "--preset", "oracle", "--resolution",
            str(a.resolution), "--workers", str(a.workers), "--no-progress", "--json",
            "--shapes-per-task", str(a.shapes_per_task)]


def summary_of(res: dict) -> dict:
    try:
        s = json.loads(res["stdout"])
    except ValueError:
        return {"error": res["stderr"][-500:]}
    return {k: s.get(k) for k in ("done", "failed", "fitted", "skipped", "pending", "stale",
                                  "skipped_no_mesh", "task_runs")}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("n", type=int)
    p.add_argument("--work", type=Path, default=None)
    p.add_argument("--real", action="store_true", help="fit every shape in the first build")
    p.add_argument("--resolution", type=int, default=16)
    p.add_argument("--no-consolidate", action="store_true")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--keep", action="store_true")
    p.add_argument("--shapes-per-task", type=int, default=1, help="the build's --shapes-per-task")
    p.add_argument("--note", default=None, help="stored with the result (e.g. the machine's load)")
    p.add_argument("--results", type=Path, default=ROOT / "bench" / "results" / "scale.jsonl",
                   help="JSON-lines file the run's row is appended to")
    a = p.parse_args(argv)
    work = a.work or Path(tempfile.mkdtemp(prefix=f"scale{a.n}_"))
    src, out = work / "src", work / "out"
    env = {**os.environ, "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
           "PREFECT_HOME": str(work / "prefect")}
    row: dict = {"n": a.n, "real": a.real, "resolution": a.resolution,
                 "shapes_per_task": a.shapes_per_task,
                 "machine": cpu_name(), "date": time.strftime("%Y-%m-%d")}
    if a.note:
        row["note"] = a.note
    t = time.perf_counter()
    make_tree(src, a.n)
    row["tree_s"] = round(time.perf_counter() - t, 1)
    if not a.real:
        t = time.perf_counter()
        row["synthesised"] = synthesise(src, out, a.resolution)
        row["synth_s"] = round(time.perf_counter() - t, 1)
    _backdate(work)                       # nothing "racily clean" in the measured runs
    steps = {}
    steps["first build" if a.real else "first check (cold cache)"] = timed(build_cmd(src, out, a), env)
    steps["no-op rerun"] = timed(build_cmd(src, out, a), env)
    tex = next(src.rglob("texture0.png"))
    os.utime(tex)
    steps["touch 1 texture"] = timed(build_cmd(src, out, a), env)
    mesh = next(m for m in sorted(src.rglob("model_normalized.obj")) if m.stat().st_size > 100)
    with open(mesh, "a") as f:
        f.write("# one changed byte\n")
    steps["1 mesh changed"] = timed(build_cmd(src, out, a), env)
    steps["status --json"] = timed([*CLI, "status", str(out), "--json"], env)
    # the first status after a build re-reads what the build changed; this one is a user's
    # second look (classifications memoised in the stat cache)
    steps["status --json again"] = timed([*CLI, "status", str(out), "--json"], env)
    if not a.no_consolidate:
        steps["consolidate"] = timed([*CLI, "consolidate", str(out)], env)
    row["steps"] = {}
    for name, res in steps.items():
        entry = {k: res[k] for k in ("seconds", "rc", "rss_mb", "tree_rss_mb")}
        if not name.startswith("status") and name != "consolidate":
            entry.update(summary_of(res))
        row["steps"][name] = entry
        print(f"{a.n:>7} {name:<26} {res['seconds']:>8.2f} s  rc {res['rc']}  "
              f"RSS {entry['rss_mb']:>5} MB (tree {entry['tree_rss_mb']:>5} MB)  "
              + " ".join(f"{k}={v}" for k, v in entry.items() if k not in
                         ("seconds", "rc", "rss_mb", "tree_rss_mb")), flush=True)
        if res["rc"] not in (0, 3):
            print(res["stderr"], file=sys.stderr)
    row["out_bytes"] = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    row["manifest_bytes"] = (out / "manifest.jsonl").stat().st_size
    row["statcache_bytes"] = (out / ".statcache.json").stat().st_size
    row["report_bytes"] = (out / "report.html").stat().st_size
    db = work / "prefect" / "prefect.db"
    row["prefect_db_bytes"] = db.stat().st_size if db.is_file() else None
    first = row["steps"].get("first build")
    if first and first.get("task_runs"):
        row["task_runs_per_s"] = round(first["task_runs"] / first["seconds"], 2)
    a.results.parent.mkdir(parents=True, exist_ok=True)
    with open(a.results, "a") as f:
        f.write(json.dumps(row) + "\n")
    print(json.dumps({k: v for k, v in row.items() if k != "steps"}))
    if not a.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
