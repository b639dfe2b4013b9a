"""`consolidate` and TetDataset at R=128 (issue 12 item 6): wall time, peak RSS, disk.

    .venv/bin/python bench/consolidate_scale.py WORK [--records 300] [--shard-size 64]

Writes K synthetic but valid records (random sdf signs, deform in [-2, 2] h, colour in
[0, 1]) on the real R=128 grid's vertex count (make_grid(128): 277,794 vertices) with
`tetrapipe.pipeline.store.write_record` and a manifest, over 3 synsets with random hex model ids
(like ShapeNet's), all in split "train". Then, each in a fresh subprocess that reports its
own VmHWM (/proc/self/status; ru_maxrss of a child is no use, Linux keeps the parent's peak
across exec):

1. consolidate float32 (from nothing),
2. consolidate float32 again (nothing changed: shards kept),
3. one record added (random id: it sorts into the middle of its synset) -> consolidate
   float32: the shards rewritten,
4. consolidate float16 (every shard rewritten: new content keys),
5. TetDataset random access: seconds per item, raw and normalised + masked.

The records are freshly written, so they are in the page cache: read times are warm-cache
figures. WORK is removed at the end unless --keep.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SYNSETS = ("02691156", "02958343", "03001627")

CHILD = r"""
import json, sys, time
sys.path.insert(0, {root!r})
from tetrapipe.pipeline.dataset import consolidate
t = time.perf_counter()
doc = consolidate({out!r}, dtype={dtype!r}, shard_size={shard_size})
wall = time.perf_counter() - t
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM")][0].split()[1]
print(json.dumps({{"wall_s": wall, "vmhwm_kb": int(hwm), "written": doc["shards_written"],
                  "kept": doc["shards_kept"], "shards": sum(len(s) for s in doc["shards"].values())}}))
"""

ACCESS = r"""
import json, sys, time
import numpy as np
import torch  # noqa: F401  (TetDataset imports it on the first item: not timed)
sys.path.insert(0, {root!r})
from tetrapipe.pipeline.dataset import TetDataset, dataset_grid
t = time.perf_counter(); edges = dataset_grid({out!r}).edges; t_grid = time.perf_counter() - t
res = {{"grid_s": t_grid}}
for name, kw in (("raw", dict(normalize=False, mask_non_surface=False)),
                 ("normalised+masked", dict(normalize=True, mask_non_surface=True, edges=edges))):
    d = TetDataset({out!r}, "train", **kw)
    idx = np.random.default_rng(0).permutation(len(d))[:{n_access}]
    t = time.perf_counter()
    s = 0.0
    for i in idx:
        s += float(d[int(i)][0, 0])        # touch the item
    res[name] = (time.perf_counter() - t) / len(idx)
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM")][0].split()[1]
res["vmhwm_kb"] = int(hwm); res["items"] = len(idx)
print(json.dumps(res))
"""


def write_records(out: Path, k: int, seed: int, resolution: int) -> tuple[int, float]:
    from tetrapipe.pipeline import manifest as mf
    from tetrapipe.pipeline import store
    from tetrapipe.pipeline.grid import make_grid

    t = time.perf_counter()
    grid = make_grid(resolution)
    print(f"make_grid({resolution}): {len(grid.vertices):,} vertices, {time.perf_counter() - t:.1f} s", flush=True)
    n = len(grid.vertices)
    rng = np.random.default_rng(seed)
    ids = set()
    t = time.perf_counter()
    for j in range(k):
        add_record(out, grid, SYNSETS[j % len(SYNSETS)], rng, ids, mf, store)
        if (j + 1) % 50 == 0:
            print(f"  {j + 1} records written, {time.perf_counter() - t:.0f} s", flush=True)
    return n, time.perf_counter() - t


def add_record(out, grid, synset, rng, ids, mf, store) -> str:
    n = len(grid.vertices)
    while True:
        mid = rng.bytes(16).hex()
        if mid not in ids:
            ids.add(mid)
            break
    sdf = rng.uniform(-1, 1, n).astype(np.float32)
    deform = rng.uniform(-2, 2, (n, 3)).astype(np.float32)
    color = rng.uniform(0, 1, (n, 3)).astype(np.float32)
    key = f"bench-{synset}-{mid}"
    meta = {"key": key, "metrics": {"fscore_h": 0.99},
            "grid": {"resolution": grid.resolution, "hash": grid.hash, "source": grid.source},
            "config": {"deform_bound2": 2.0}}
    store.write_record(mf.record_folder(out, synset, mid), sdf=sdf, deform=deform, color=color,
                       meta=meta)
    mf.Manifest(out).append({"synset": synset, "model_id": mid, "status": "done",
                             "record_key": key, "split": "train"})
    return f"{synset}/{mid}"


def run_child(code: str) -> dict:
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    if r.returncode:
        raise SystemExit(f"child failed:\n{r.stderr}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("work", type=Path)
    ap.add_argument("--records", type=int, default=300)
    ap.add_argument("--shard-size", type=int, default=64)
    ap.add_argument("--access", type=int, default=200, help="random items timed")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resolution", type=int, default=128, help="(a smaller one to try the script)")
    ap.add_argument("--keep", action="store_true")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from tetrapipe.pipeline import manifest as mf
    from tetrapipe.pipeline import store
    from tetrapipe.pipeline.grid import make_grid

    out = args.work / "out"
    if out.exists():
        raise SystemExit(f"{out} exists: give a new WORK folder")
    rows = []
    try:
        n, t_write = write_records(out, args.records, args.seed, args.resolution)
        src = du(out)
        print(f"{args.records} records written in {t_write:.0f} s "
              f"({t_write / args.records:.2f} s each), {src / 1e9:.2f} GB of sample.npz etc.",
              flush=True)
        kw = dict(root=str(ROOT), out=str(out), shard_size=args.shard_size)
        cons = out / "consolidated"

        def access():
            a = run_child(ACCESS.format(root=str(ROOT), out=str(out), n_access=args.access))
            print(f"TetDataset random access ({a['items']} items, warm cache): "
                  f"raw {a['raw'] * 1e3:.2f} ms/item, normalised+masked "
                  f"{a['normalised+masked'] * 1e3:.2f} ms/item; peak RSS {a['vmhwm_kb'] / 1024:.0f} MiB "
                  f"(grid for the edges {a['grid_s']:.1f} s)", flush=True)
            return a

        def step(label, dtype):
            r = run_child(CHILD.format(dtype=dtype, **kw))
            r.update(label=label, dtype=dtype, size=du(cons))
            rows.append(r)
            print(f"{label}: {r['wall_s']:.1f} s, peak RSS (VmHWM) {r['vmhwm_kb'] / 1024:.0f} MiB, "
                  f"{r['written']} of {r['shards']} shards written, {r['kept']} kept, "
                  f"consolidated/ {r['size'] / 1e9:.3f} GB", flush=True)
            return r

        step("float32, first", "float32")
        before = {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in cons.rglob("shard_*.npy")}
        step("float32, rerun, nothing changed", "float32")
        grid = make_grid(args.resolution)
        rng = np.random.default_rng(args.seed + 1)
        ids = {p.name for s in SYNSETS for p in (out / s).iterdir()}
        key = add_record(out, grid, SYNSETS[0], rng, ids, mf, store)
        doc = json.loads((cons / "splits.json").read_text())
        pos = [k for k in doc["splits"]["train"] if k.startswith(SYNSETS[0] + "/")]
        pos = sum(k < key for k in pos)
        step(f"float32, 1 record added ({key}: position {pos} of {SYNSETS[0]})", "float32")
        after = {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in cons.rglob("shard_*.npy")}
        untouched = sum(after.get(p) == v for p, v in before.items())
        print(f"  shards untouched (same inode and mtime): {untouched} of {len(before)}; "
              f"files now {len(after)}", flush=True)
        acc = {"float32": access()}
        step("float16, from the float32 shards", "float16")
        acc["float16"] = access()
        print(json.dumps({"records": args.records, "num_vertices": n, "shard_size": args.shard_size,
                          "steps": rows, "access": acc}))
    finally:
        if not args.keep:
            shutil.rmtree(args.work, ignore_errors=True)


if __name__ == "__main__":
    main()
