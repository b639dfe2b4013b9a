"""`tetrapipe status OUT --json` of two checkouts on the same output, alternated.

    .venv/bin/python bench/status_ab.py OUT --base /work/base [--rounds 3]

OUT: a build output (e.g. the one `bench/scale.py N --keep` leaves in WORK/out). --base: a
second checkout of the project (e.g. `git worktree add /work/base <commit>`), run with this
venv (a checkout's own packages come first on sys.path with `python -m`). Each checkout keeps
its own copy of OUT/.statcache.json (their memo formats may differ), put in place before
each of its runs; both are warmed once (memos written), then timed alternately (wall time,
peak RSS of the process), so load changes hit both alike. Prints one row per run and the
median ratio base / this. The two documents must be equal as JSON (exit status 1 if not).
"""
from __future__ import annotations

import argparse
import json
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CACHE = ".statcache.json"


def run_status(checkout: Path, out: Path) -> tuple[float, float, str]:
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "tetrapipe.flows.cli", "status", str(out), "--json"],
                       cwd=checkout, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{checkout}: status failed ({p.returncode}): {p.stderr[-2000:]}")
    rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return wall, rss, p.stdout


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--base", type=Path, required=True)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args(argv)
    live = a.out / CACHE
    tmp = Path(tempfile.mkdtemp(prefix="status_ab_"))
    caches = {name: tmp / f"{name}.json" for name in ("base", "this")}
    for name in caches:
        shutil.copy2(live, caches[name])
    checkouts = {"base": a.base.resolve(), "this": ROOT}
    docs, times = {}, {"base": [], "this": []}

    def one(name: str, timed: bool) -> None:
        shutil.copy2(caches[name], live)
        wall, rss, doc = run_status(checkouts[name], a.out)
        shutil.copy2(live, caches[name])          # its memos, for its next run
        docs[name] = doc
        if timed:
            times[name].append(wall)
            print(f"{name:5s} {wall:7.2f} s  (peak RSS of the children so far {rss:6.0f} MB)",
                  flush=True)

    for name in caches:                           # warm: each writes its own memos
        one(name, timed=False)
    for _ in range(a.rounds):
        for name in caches:
            one(name, timed=True)
    shutil.copy2(caches["this"], live)
    # equal as JSON (the text may differ: shape lines are compact since orjson writes them)
    same = json.loads(docs["base"]) == json.loads(docs["this"])
    identical = docs["base"] == docs["this"]
    b, t = statistics.median(times["base"]), statistics.median(times["this"])
    print(f"median base {b:.2f} s, this {t:.2f} s, base / this {b / t:.2f}; "
          f"documents {'equal' if same else 'DIFFER'} as JSON"
          f"{', byte-identical' if identical else ''}")
    shutil.rmtree(tmp)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
