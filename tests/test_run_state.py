"""The build's final flow-run state and the CLI's exit status (issue 12 item 7), against the
Prefect test-harness server: Completed (all done) / Partial (a COMPLETED-type state: some
failed, at most --max-failed) / Failed (more failed, or none done), model folders without a
mesh skipped; and the CLI conventions of item 8 (-h, --version, flags without a type)."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tetrapipe.flows.build import (
    EXIT_FAILED,
    EXIT_PARTIAL,
    BuildArgumentError,
    build_verdict,
    check_max_failed,
)
from tetrapipe.flows.cli import app, package_version

SMOKE = ["--preset", "smoke", "--resolution", "16", "--runner", "thread", "--no-progress"]
runner = CliRunner()


# ----------------------------------------------------------------------------- the verdict
def test_build_verdict_states_and_exit_codes():
    assert build_verdict(3, 0, 3, 1.0)[:2] == ("Completed", 0)
    assert build_verdict(2, 1, 3, 1.0)[:2] == ("Partial", EXIT_PARTIAL) == ("Partial", 3)
    assert build_verdict(2, 1, 3, 1 / 3)[:2] == ("Partial", 3)          # at max-failed
    assert build_verdict(2, 1, 3, 0.33)[:2] == ("Failed", EXIT_FAILED) == ("Failed", 4)
    assert build_verdict(2, 1, 3, 0.0)[:2] == ("Failed", 4)
    assert build_verdict(0, 3, 3, 1.0)[:2] == ("Failed", 4)            # none done
    assert build_verdict(0, 0, 0, 1.0)[:2] == ("Failed", 4)            # nothing to build
    assert build_verdict(2, 0, 3, 0.0)[:2] == ("Partial", 3)           # one not attempted


@pytest.mark.parametrize("bad", [-0.1, 1.5, "x", None, float("nan"), True])
def test_max_failed_must_be_a_fraction(bad):
    with pytest.raises(BuildArgumentError, match="max_failed"):
        check_max_failed(bad)
    assert check_max_failed("0.25") == 0.25 and check_max_failed(0) == 0.0


def test_deploy_defaults_take_max_failed():
    from tetrapipe.flows.deploy import DeployError, build_defaults

    assert build_defaults(max_failed=0.05)["max_failed"] == 0.05
    with pytest.raises(DeployError, match="max_failed"):
        build_defaults(max_failed=2)


# ----------------------------------------------------------------------------- the server
def _server_state(flow_run_id: str):
    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as client:
        return client.read_flow_run(flow_run_id).state


def _flow_run_events(flow_run_id: str, want: str, timeout: float = 30.0) -> list[str]:
    """Event names of the flow run on the server, polled until `want` is among them (events
    are persisted asynchronously)."""
    from prefect.client.orchestration import get_client

    deadline = time.monotonic() + timeout
    with get_client(sync_client=True) as client:
        while True:
            r = client.request("POST", "/events/filter", json={
                "filter": {"any_resource": {"id": [f"prefect.flow-run.{flow_run_id}"]}},
                "limit": 50})
            names = [e["event"] for e in r.json()["events"]]
            if want in names or time.monotonic() > deadline:
                return names
            time.sleep(0.5)


def _cli_build(src, out, *extra):
    res = runner.invoke(app, ["build", str(src), str(out), *SMOKE, "--json", *extra])
    summary = json.loads(res.stdout) if res.stdout.strip().startswith("{") else None
    return res, summary


@pytest.fixture
def car_tree(toy_tree_bad, tmp_path):
    """A source of one good car, one malformed car (unreadable) and one model folder
    without its mesh, copied from the toy tree (so a test may remove entries)."""
    from tetrapipe.toydata.toy import BAD_SYNSET

    src = tmp_path / "src"
    for model_id in ("toy_car_0", "toy_garbage_0", "toy_missing_0"):
        shutil.copytree(toy_tree_bad / BAD_SYNSET / model_id, src / BAD_SYNSET / model_id)
    return src


def test_partial_failed_completed_against_the_server(car_tree, tmp_path, prefect_harness):
    """One malformed shape, --max-failed 1.0: Partial (COMPLETED type, event prefect.flow-run.Partial), exit 3;
    the same with --max-failed 0.0: Failed, exit 4; without the malformed one: Completed,
    exit 0; the mesh-less folder is skipped throughout, never failed."""
    from prefect.client.schemas.objects import StateType

    from tetrapipe.toydata.toy import BAD_SYNSET

    out = tmp_path / "out"
    res, s = _cli_build(car_tree, out, "--max-failed", "1.0")
    assert res.exit_code == 3, res.output
    assert (s["done"], s["failed"], s["skipped_no_mesh"], s["state"]) == (1, 1, 1, "Partial")
    assert s["exit_code"] == 3 and s["failed_fraction"] == 0.5
    st = _server_state(s["flow_run_id"])
    assert (st.type, st.name) == (StateType.COMPLETED, "Partial")
    assert "1 failed" in st.message and "1 skipped (no mesh)" in st.message
    assert "prefect.flow-run.Partial" in _flow_run_events(s["flow_run_id"], "prefect.flow-run.Partial")
    assert "state Partial (exit 3)" in res.stderr
    # status and the report agree: the mesh-less folder is skipped, not failed
    res_st = runner.invoke(app, ["status", str(out), "--json"])
    doc = json.loads(res_st.stdout)
    assert (doc["done"], doc["failed"], doc["skipped_no_mesh"]) == (1, 1, 1), res_st.output
    by_id = {x["model_id"]: x["status"] for x in doc["shapes"]}
    assert by_id == {"toy_car_0": "done", "toy_garbage_0": "failed", "toy_missing_0": "skipped"}
    assert "skipped (no mesh) 1" in runner.invoke(app, ["status", str(out)]).stdout
    html = (out / "report.html").read_text()
    assert "skipped (no mesh)" in html and "<h2>Failures (1)</h2>" in html
    # the same dataset, no refit: 1 of 2 failed is above --max-failed 0.0 ...
    res, s = _cli_build(car_tree, out, "--max-failed", "0.0")
    assert res.exit_code == 4, res.output
    assert (s["state"], s["exit_code"], s["fitted"], s["max_failed"]) == ("Failed", 4, 0, 0.0)
    st = _server_state(s["flow_run_id"])
    assert (st.type, st.name) == (StateType.FAILED, "Failed") and "above max_failed" in st.message
    # ... and at --max-failed 0.5 (1 of 2), not
    res, s = _cli_build(car_tree, out, "--max-failed", "0.5")
    assert res.exit_code == 3 and s["state"] == "Partial", res.output
    # without the malformed shape: every shape with a mesh is done -> Completed
    shutil.rmtree(car_tree / BAD_SYNSET / "toy_garbage_0")
    res, s = _cli_build(car_tree, out)
    assert res.exit_code == 0, res.output
    assert (s["state"], s["done"], s["failed"], s["skipped_no_mesh"]) == ("Completed", 1, 0, 1)
    assert s["max_failed"] == 0.05                  # the default, as README's deployment has it
    st = _server_state(s["flow_run_id"])
    assert (st.type, st.name) == (StateType.COMPLETED, "Completed")
    assert json.loads((out / "build.json").read_text())["summary"]["state"] == "Completed"
    # only the folder without a mesh: no shape done is never a success
    shutil.rmtree(car_tree / BAD_SYNSET / "toy_car_0")
    res, s = _cli_build(car_tree, out)
    assert res.exit_code == 4, res.output
    assert (s["state"], s["done"], s["failed"], s["skipped_no_mesh"]) == ("Failed", 0, 0, 1)
    assert _server_state(s["flow_run_id"]).type == StateType.FAILED


def test_zero_done_is_failed_and_python_callers_get_the_summary(toy_tree_bad, tmp_path,
                                                                prefect_harness):
    """A build whose only shape fails: the run is Failed, a plain call still returns the
    summary (exit_code 4), return_state=True gives the Failed state with the summary as its
    result, and run_build_cli exits 4."""
    from prefect.client.schemas.objects import StateType

    from tetrapipe.flows.build import build_dataset
    from tetrapipe.flows.build_cli import run_build_cli
    from tetrapipe.toydata.toy import BAD_SYNSET

    src, out = tmp_path / "src", tmp_path / "out"
    shutil.copytree(toy_tree_bad / BAD_SYNSET / "toy_noface_0", src / BAD_SYNSET / "toy_noface_0")
    kw = dict(source=str(src), out=str(out), preset="smoke", resolution=16, runner="thread")
    s = build_dataset(**kw)
    assert isinstance(s, dict)
    assert (s["state"], s["exit_code"], s["done"], s["failed"]) == ("Failed", 4, 0, 1)
    assert "no shape is done" in s["state_message"]
    assert _server_state(s["flow_run_id"]).type == StateType.FAILED
    state = build_dataset(**kw, return_state=True)
    assert state.is_failed() and state.name == "Failed"
    assert state.result(raise_on_failure=False)["exit_code"] == 4
    assert run_build_cli(**kw, progress=False, err=lambda m: None) == 4
    # bad parameters still raise (and exit 2), before any state
    with pytest.raises(BuildArgumentError, match="max_failed"):
        build_dataset(**kw, max_failed=1.5)
    assert run_build_cli(**kw, max_failed=-1, progress=False, err=lambda m: None) == 2


def test_all_done_is_completed(procedural_tree, tmp_path, prefect_harness):
    from prefect.client.schemas.objects import StateType

    from tetrapipe.flows.build import build_dataset

    state = build_dataset(source=str(procedural_tree), out=str(tmp_path / "out"), limit=1,
                          preset="smoke", resolution=16, runner="thread", return_state=True)
    assert (state.type, state.name) == (StateType.COMPLETED, "Completed")
    s = state.result()
    assert (s["state"], s["exit_code"], s["done"], s["skipped_no_mesh"]) == ("Completed", 0, 1, 0)
    st = _server_state(s["flow_run_id"])
    assert (st.type, st.name) == (StateType.COMPLETED, "Completed")


def test_build_rejects_a_bad_max_failed_with_exit_2(procedural_tree, tmp_path):
    res = runner.invoke(app, ["build", str(procedural_tree), str(tmp_path / "o"),
                              "--max-failed", "1.5"])
    assert res.exit_code == 2 and not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- CLI conventions
def _commands():
    import typer.main

    return sorted(typer.main.get_command(app).commands)


def test_dash_h_is_help_everywhere():
    top = runner.invoke(app, ["-h"])
    assert top.exit_code == 0 and "Usage" in top.output and "build" in top.output
    assert top.output == runner.invoke(app, ["--help"]).output
    for name in _commands():
        res = runner.invoke(app, [name, "-h"])
        assert res.exit_code == 0, (name, res.output)
        assert res.output == runner.invoke(app, [name, "--help"]).output, name


def test_version():
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0
    assert res.output.strip() == f"tetrapipe {package_version()}"
    assert package_version() not in ("", "unknown")      # the project is installed in the venv
    script = Path(sys.executable).with_name("tetrapipe")
    out = subprocess.run([str(script), "--version"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == f"tetrapipe {package_version()}", out


def test_flags_are_shown_without_a_value_type():
    import re

    res = runner.invoke(app, ["build", "--help"])
    assert res.exit_code == 0
    lines = res.output.splitlines()

    def row(opt):         # the option's own row of the options panel
        return next(line for line in lines if re.match(rf"\W*{re.escape(opt)}\b", line))

    for flag in ("--json", "--fail-fast", "--verify", "--progress"):
        assert "<bool>" not in row(flag), row(flag)
    assert "<int>" in row("--workers") and "FRACTION" in row("--max-failed")
    assert "<toy|smoke|paper" in row("--preset") and "oracle>" in res.output  # the registry's
    # our flags all go through _flag (metavar ""); only typer's own --help row keeps its type
    for name in _commands():
        out = runner.invoke(app, [name, "--help"]).output
        typed = [ln for ln in out.splitlines() if "<bool>" in ln and "--help" not in ln]
        assert not typed, (name, typed)
