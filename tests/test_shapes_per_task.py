"""`--shapes-per-task K` (issue 12 item 3): K shapes per Prefect task run, the same records,
deterministic failures recorded as usual, a shape that raises run again alone with the
one-shape retries; task-run counts checked against the test-harness server."""
from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from tetrapipe.flows import build as fb
from tetrapipe.flows.build import BuildArgumentError, build_dataset, check_shapes_per_task
from tetrapipe.flows.cli import app
from tetrapipe.pipeline import manifest as mf

KW = dict(preset="smoke", resolution=16, workers=2, runner="thread")


def _task_run_names(flow_run_id: str) -> list[str]:
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    with get_client(sync_client=True) as client:
        runs = client.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[flow_run_id])))
    return sorted(r.name for r in runs)


def _keys(out):
    return {p.parent.name: json.loads(p.read_text())["key"] for p in out.glob("*/*/meta.json")}


def test_chunks_give_the_same_records_with_fewer_task_runs(procedural_tree, tmp_path, prefect_harness):
    one = build_dataset(source=str(procedural_tree), out=str(tmp_path / "one"), limit=3, **KW)
    three = build_dataset(source=str(procedural_tree), out=str(tmp_path / "three"), limit=3,
                          shapes_per_task=2, **KW)
    assert one["done"] == three["done"] == 3 and three["fitted"] == 3
    assert (one["task_runs"], three["task_runs"]) == (3, 2)          # ceil(3 / 2)
    assert _keys(tmp_path / "one") == _keys(tmp_path / "three") and len(_keys(tmp_path / "one")) == 3
    names = _task_run_names(three["flow_run_id"])
    assert len(names) == 2 and all(n.startswith(("fit 2 shapes from ", "fit 1 shapes from ")) for n in names)
    # a rerun: done shapes get no task run, chunked or not
    again = build_dataset(source=str(procedural_tree), out=str(tmp_path / "three"), limit=3,
                          shapes_per_task=2, **KW)
    assert (again["fitted"], again["skipped"], again["task_runs"]) == (0, 3, 0)


def test_a_bad_mesh_in_a_chunk_fails_alone(toy_tree_bad, tmp_path, prefect_harness):
    from tetrapipe.toydata.toy import BAD_SYNSET

    s = build_dataset(source=str(toy_tree_bad), out=str(tmp_path / "out"), synsets=[BAD_SYNSET],
                      shapes_per_task=3, **KW)
    assert s["done"] == 1 and s["failed"] >= 2, s
    assert s["task_runs"] == -(-s["shapes"] // 3)                      # deterministic: no reruns
    assert mf.read_failure(tmp_path / "out" / BAD_SYNSET / "toy_garbage_0")["reason"] == "unreadable"


def test_a_shape_that_raises_runs_again_alone(procedural_tree, tmp_path, prefect_harness, monkeypatch):
    """A transient error inside a chunk: that shape is handed to a fit-shape task of its own
    (with its retries), the chunk's other shapes are not run again."""
    calls: list[str] = []
    real = fb.process_shape
    victim = {}

    def flaky(job):
        calls.append(job.model_id)
        if not victim:
            victim["id"] = job.model_id
        if job.model_id == victim["id"] and calls.count(job.model_id) == 1:
            raise OSError("disk hiccup (injected)")
        return real(job)

    monkeypatch.setattr(fb, "process_shape", flaky)
    s = build_dataset(source=str(procedural_tree), out=str(tmp_path / "out"), limit=3,
                      shapes_per_task=3, **KW)
    assert s["done"] == 3 and s["failed"] == 0, s
    assert s["task_runs"] == 2                                  # the chunk, then the one alone
    assert calls.count(victim["id"]) == 2 and len(calls) == 4   # the others ran once
    names = _task_run_names(s["flow_run_id"])
    assert len(names) == 2 and sum(n.startswith("fit 3 shapes from ") for n in names) == 1
    assert any(n.endswith("/" + victim["id"]) and "shapes" not in n for n in names)  # alone


@pytest.mark.parametrize("bad", [0, -1, "x", 1.5, True, None])
def test_shapes_per_task_must_be_a_positive_integer(bad):
    with pytest.raises(BuildArgumentError, match="shapes_per_task"):
        check_shapes_per_task(bad)
    assert check_shapes_per_task("4") == 4


def test_cli_and_deploy_take_the_option(tmp_path):
    from tetrapipe.flows.deploy import DeployError, build_defaults

    res = CliRunner().invoke(app, ["build", str(tmp_path), str(tmp_path / "o"), "--shapes-per-task", "0"])
    assert res.exit_code == 2
    assert build_defaults(shapes_per_task=8)["shapes_per_task"] == 8
    with pytest.raises(DeployError, match="shapes_per_task"):
        build_defaults(shapes_per_task=0)
