"""Dataset build throughput and overhead (the build-dataset flow, process runner).

    .venv/bin/python bench/build.py [--preset smoke|toy] [--per-category N] [--samples]
                                    [--workers 1 2] [--dask]

--dask: instead, 2 process workers vs 2 Dask workers in one run: the process runner; the
dask runner on the local cluster tetrapipe.flows.build starts (no address); and the dask runner on a
separate LocalCluster given by address, whose workers run the one-thread preload
(DASK_PRELOAD, as the Dask workers in compose.yaml do).

Builds the procedural toy tree (per_category models per category, optionally pymeshlab's
samples) from scratch once per worker count, in one process against one Prefect server
(a temporary local one unless PREFECT_API_URL is set; started before timing). Prints:
- shapes/hour for each worker count and the 2-vs-1 ratio;
- overhead per shape as a fraction of fit time: (Prefect task-run duration - time inside
  fit_shape) / time inside fit_shape, where the task-run duration is Prefect's own record
  (Running -> Completed); it holds the engine's state updates and result persistence,
  dispatch to the worker process, ingest and the record writes (npz, ply, preview render);
- build efficiency: sum of fit_shape time / (workers x wall time): what start-up (worker
  spawn, imports), the flow's bookkeeping and load imbalance at the tail leave;
- peak RSS per worker process (ru_maxrss, MiB).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")


def task_run_seconds(flow_run_id: str) -> dict[str, float]:
    """{task run name: seconds Running -> end} of a flow run's fit-shape tasks."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    out, runs = {}, []
    flt = FlowRunFilter(id=FlowRunFilterId(any_=[flow_run_id]))
    with get_client(sync_client=True) as c:
        while True:   # the API pages at 200
            page = c.read_task_runs(flow_run_filter=flt, limit=200, offset=len(runs))
            runs += page
            if len(page) < 200:
                break
    for tr in runs:
        if tr.name.startswith("fit ") and tr.start_time and tr.end_time:
            out[tr.name[4:]] = (tr.end_time - tr.start_time).total_seconds()
    return out


#: the Dask workers' preload (compose.yaml's dask-worker --preload): torch, drjit and BLAS on
#: one thread per worker process, like tetrapipe.pipeline.workers' own processes
DASK_PRELOAD = "from tetrapipe.flows.worker_init import init_worker\ninit_worker(orphan_check_s=0)\n"


def run(src: Path, workers: int, preset: str, resolution: int | None, runner: str = "process",
        dask_address: str | None = None) -> dict:
    from tetrapipe.flows.build import build_dataset, progress_listener

    outcomes = []

    def listen(ev):
        if ev["event"] == "shape":
            outcomes.append(ev["outcome"])

    with tempfile.TemporaryDirectory(prefix="bench_build_") as tmp:
        t0 = time.perf_counter()
        with progress_listener(listen):
            summary = build_dataset(source=str(src), out=str(Path(tmp) / "out"), preset=preset,
                                    resolution=resolution, workers=workers, runner=runner,
                                    dask_address=dask_address)
        wall = time.perf_counter() - t0
    fitted = [o for o in outcomes if o["status"] == "fitted"]
    durations = task_run_seconds(summary["flow_run_id"])
    over = [(durations[f"{o['synset']}/{o['model_id']}"] - o["fit_seconds"]) / o["fit_seconds"]
            for o in fitted if f"{o['synset']}/{o['model_id']}" in durations]
    in_worker = [(o["task_seconds"] - o["fit_seconds"]) / o["fit_seconds"] for o in fitted]
    fit_sum = sum(o["fit_seconds"] for o in fitted)
    rss: dict[int, float] = {}
    for o in fitted:
        w = o["worker"]
        rss[w["pid"]] = max(rss.get(w["pid"], 0.0), w["peak_rss_mb"])
    return {"workers": workers, "runner": runner + (" (address)" if dask_address else ""),
            "shapes": len(fitted), "failed": summary["failed"], "wall": wall,
            "per_hour": 3600.0 * len(fitted) / wall, "fit_mean": fit_sum / max(1, len(fitted)),
            "overhead": statistics.mean(over) if over else float("nan"),
            "overhead_max": max(over) if over else float("nan"),
            "in_worker": statistics.mean(in_worker) if in_worker else float("nan"),
            "efficiency": fit_sum / (workers * wall), "rss": sorted(rss.values())}


def dask_rows(src: Path, preset: str, resolution: int | None, reverse: bool = False) -> list[dict]:
    """process x2, dask x2 (tetrapipe.flows.build's local cluster), dask x2 by address (own cluster);
    reverse: in the opposite order. Rows are returned process first either way."""
    from distributed import LocalCluster
    from prefect.client.orchestration import get_client

    def by_address() -> dict:
        # the cluster's workers report their task runs to this process's Prefect server
        api = str(get_client(sync_client=True).api_url).rstrip("/")
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                          dashboard_address=None, preload=[DASK_PRELOAD],
                          env={"PREFECT_API_URL": api}) as cluster:
            return run(src, 2, preset, resolution, "dask", cluster.scheduler_address)

    steps = [lambda: run(src, 2, preset, resolution, "process"),
             lambda: run(src, 2, preset, resolution, "dask"), by_address]
    rows = [f() for f in (reversed(steps) if reverse else steps)]
    return rows[::-1] if reverse else rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="smoke", choices=["smoke", "toy", "paper"])
    ap.add_argument("--resolution", type=int, default=None)
    ap.add_argument("--per-category", type=int, default=2)
    ap.add_argument("--samples", action="store_true", help="add pymeshlab's sample meshes")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--dask", action="store_true",
                    help="2 process workers vs 2 Dask workers (local cluster, and by address)")
    ap.add_argument("--reverse", action="store_true",
                    help="with --dask: the dask rows first (order effects on a shared machine)")
    args = ap.parse_args()

    from prefect import flow

    from tetrapipe.toydata.toy import make_toy_tree

    @flow(name="bench-warm-up")
    def warm_up() -> int:
        return 1

    warm_up()   # start the Prefect server outside the timings
    with tempfile.TemporaryDirectory(prefix="bench_src_") as src:
        make_toy_tree(src, samples=args.samples, per_category=args.per_category)
        if args.dask:
            rows = dask_rows(Path(src), args.preset, args.resolution, args.reverse)
        else:
            rows = [run(Path(src), w, args.preset, args.resolution) for w in args.workers]
    print(f"preset {args.preset}, {rows[0]['shapes']} shapes, {os.cpu_count()} CPUs")
    print(f"{'runner':>15} {'workers':>7} {'wall s':>7} {'shapes/h':>9} {'fit s/shape':>11} "
          f"{'overhead':>9} {'(max)':>7} {'in-worker':>9} {'efficiency':>10}  peak RSS/worker MiB")
    for r in rows:
        print(f"{r['runner']:>15} {r['workers']:>7} {r['wall']:>7.1f} {r['per_hour']:>9.1f} "
              f"{r['fit_mean']:>11.2f} "
              f"{100 * r['overhead']:>8.2f}% {100 * r['overhead_max']:>6.2f}% "
              f"{100 * r['in_worker']:>8.2f}% {100 * r['efficiency']:>9.1f}%  "
              + ", ".join(f"{m:.0f}" for m in r["rss"]))
    if args.dask:
        base = rows[0]["per_hour"]
        for r in rows[1:]:
            print(f"throughput {r['runner']} vs process (2 workers each): "
                  f"{r['per_hour'] / base:.2f}")
        return
    by = {r["workers"]: r for r in rows}
    if 1 in by and 2 in by:
        print(f"throughput ratio 2 vs 1 workers: {by[2]['per_hour'] / by[1]['per_hour']:.2f}")


if __name__ == "__main__":
    main()
