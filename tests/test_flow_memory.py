"""The build flow forgets each task run once its result is read (tetrapipe.flows.build.forget_task_run).

Prefect 3 keeps, for the flow's life, a cancel event per task run in the thread pool runner
and a link from each result (and its items) to its state in the flow run context; at 50,000
task runs that was ~350 MB of flow RSS (BENCHMARKS.md, "Prefect at 10,000 and 50,000 task
runs"). The control half of the test shows what Prefect keeps without the helper, so a
Prefect that stops keeping it fails here and the helper can go.
"""
from __future__ import annotations

import pickle

from prefect import flow, task
from prefect.context import FlowRunContext
from prefect.task_runners import ThreadPoolTaskRunner

from tetrapipe.flows.build import forget_task_run


@task
def _outcome(i: int) -> dict:
    # through pickle, as from a worker process: keys of its own, linked like the values
    return pickle.loads(pickle.dumps({"synset": "s", "model_id": f"m{i}", "status": "failed",
                                      "seconds": i / 7}))


@flow
def _submit_all(n: int, forget: bool) -> tuple[int, int]:
    ctx = FlowRunContext.get()
    with ThreadPoolTaskRunner(max_workers=2) as tr:
        results = []
        for i in range(n):
            fut = tr.submit(_outcome, {"i": i})
            res = fut.result()
            results.append(res)
            if forget:
                forget_task_run(tr, fut, res)
        linked = sum(any(id(x) in ctx.run_results for x in (r, *r, *r.values()))
                     for r in results)
        return len(tr._cancel_events), linked


def test_forget_task_run_drops_the_runner_and_context_state(prefect_harness):
    events, linked = _submit_all(6, forget=False)
    assert events == 6 and linked == 6           # what Prefect keeps per task run
    events, linked = _submit_all(6, forget=True)
    assert events == 0 and linked == 0


def test_forget_task_run_tolerates_runners_and_results_without_that_state():
    class Bare:
        pass

    forget_task_run(Bare(), Bare(), None)        # no flow context, no _cancel_events
    forget_task_run(Bare(), Bare(), [{"a": 1}])
