"""Prefect's conventions for the build (issue 23), piece by piece: per-dataset artifact keys,
the report link, the shape's bounded log for its task run, one console for the progress bar
and Prefect's log lines, deployment concurrency, choices from the registries."""
from __future__ import annotations

import hashlib
import io
import logging
import os
import re
import subprocess
import sys

import pytest

from tetrapipe.flows.artifacts import artifact_key, dataset_label, report_link
from tetrapipe.flows.shape_job import LOG_HEAD, LOG_LINE_CHARS, LOG_LINES, FitLog


def test_dataset_label_and_artifact_keys(tmp_path):
    a, b = tmp_path / "x" / "Demo Out" / "dataset", tmp_path / "y" / "Demo Out" / "dataset"
    assert dataset_label(a) == "Demo Out/dataset"
    ka, kb = artifact_key("report", a), artifact_key("report", b)
    assert ka.startswith("build-report-demo-out-dataset-")
    assert re.fullmatch(r"[a-z0-9-]+", ka)                   # Prefect's rule for keys
    assert ka != kb                                          # same name elsewhere: another key
    assert ka.endswith(hashlib.sha256(os.path.realpath(a).encode()).hexdigest()[:8])
    # a symlink to the same folder is the same dataset
    a.mkdir(parents=True)
    (tmp_path / "link").symlink_to(a)
    assert artifact_key("progress", tmp_path / "link") == artifact_key("progress", a)
    assert artifact_key("progress", a) != ka                 # one key per kind
    # hostile names never leave the key's alphabet
    assert re.fullmatch(r"[a-z0-9-]+", artifact_key("summary", tmp_path / "<x>\n;rm" / "..a"))


def test_report_link_under_a_base_url(tmp_path):
    out = tmp_path / "data" / "sets" / "cars 1"
    out.mkdir(parents=True)
    assert report_link(out, env={}) is None                  # no base URL: the path is shown
    env = {"TETRAPIPE_REPORT_URL": "https://h.example/d/"}
    assert report_link(out, env=env) == "https://h.example/d/cars%201/report.html"
    env["TETRAPIPE_REPORT_ROOT"] = str(tmp_path / "data")
    assert report_link(out, env=env) == "https://h.example/d/sets/cars%201/report.html"
    env["TETRAPIPE_REPORT_ROOT"] = str(tmp_path / "elsewhere")
    assert report_link(out, env=env) is None                 # OUT is not under the served root


def test_fit_log_is_bounded_and_keeps_head_and_tail(tmp_path):
    log = FitLog(tmp_path / "fit.log")
    n = 1000
    for i in range(n):
        log(f"line {i} " + "x" * (2 * LOG_LINE_CHARS if i == 3 else 0),
            logging.WARNING if i == 999 else logging.INFO)
    log.close()
    lines = log.lines()
    assert len(lines) == LOG_LINES + 1                       # + the "left out" marker
    assert [t for _, t in lines[:2]] == ["line 0 ", "line 1 "]
    assert lines[-1] == [logging.WARNING, "line 999 "]
    assert f"{n - LOG_LINES} log lines left out" in lines[LOG_HEAD][1]
    assert max(len(t) for _, t in lines) <= LOG_LINE_CHARS
    # the file has every line
    assert len((tmp_path / "fit.log").read_text().splitlines()) == n


def test_fit_log_summary_gives_the_quality_verdict():
    log = FitLog()
    meta = {"warnings": ["texture missing"], "timings": {"init_s": 1.25, "fit_s": 10.0},
            "metrics": {"chamfer_l1": 0.002, "fscore_h": 0.85, "oracle": {"chamfer_l1": 0.004}}}
    log.summary(meta, {"minimum": {"fscore_h": 0.9}})
    text = [(lv, t) for lv, t in log.lines()]
    assert (logging.WARNING, "warning: texture missing") in text
    assert any(t.startswith("timings: init_s 1.2 s") for _, t in text)
    assert any("chamfer_l1 0.002 (oracle 0.004)" in t for _, t in text)
    (verdict,) = [(lv, t) for lv, t in text if t.startswith("quality:")]
    assert verdict[0] == logging.WARNING and "fscore_h" in verdict[1] and "low" in verdict[1]
    ok = FitLog()
    ok.summary({"metrics": {"fscore_h": 0.95}}, None)        # the default gate: fscore_h>=0.9
    assert ok.lines()[-1] == [logging.INFO, "quality: ok"]


def test_progress_bar_and_prefect_logs_share_one_console(prefect_harness):
    """While the bar is live every Prefect console handler prints through the bar's console
    (rich puts each line above the bar); afterwards each has its own again."""
    from prefect.logging.handlers import PrefectConsoleHandler
    from rich.console import Console

    from tetrapipe.flows.build_cli import ProgressBar, _prefect_console_handlers

    extra = PrefectConsoleHandler()
    extra.console = Console(file=io.StringIO())
    logging.getLogger("prefect.test_console").addHandler(extra)
    try:
        handlers = _prefect_console_handlers()
        assert extra in handlers and len(handlers) >= 2
        own = {id(h): h.console for h in handlers}
        bar = ProgressBar(True)
        bar({"event": "start", "total": 3, "completed": 0, "counts": {}})
        try:
            shared = bar.progress.console
            assert all(h.console is shared for h in handlers)
        finally:
            bar.close()
        assert all(h.console is own[id(h)] for h in handlers)
    finally:
        logging.getLogger("prefect.test_console").removeHandler(extra)


def test_deployment_concurrency_config():
    from tetrapipe.flows.deploy import DeployError, concurrency

    c = concurrency()
    assert (c.limit, c.collision_strategy.value) == (1, "ENQUEUE")
    assert concurrency(3, "cancel-new").collision_strategy.value == "CANCEL_NEW"
    assert concurrency(0) is None and concurrency(None) is None
    for bad in ((-1, "enqueue"), (1.5, "enqueue"), (1, "later")):
        with pytest.raises(DeployError):
            concurrency(*bad)


@pytest.mark.parametrize("args", [["build", "s", "o", "--preset", "nope"],
                                  ["build", "s", "o", "--runner", "ray"],
                                  ["build", "s", "o", "--boundary", "sphere"],
                                  ["export", "o", "d", "--format", "npz"],
                                  ["train", "d", "r", "--preset", "huge"]])
def test_bad_choices_exit_2_at_once(args, tmp_path):
    """A bad --preset / --runner / --boundary / --format is refused by the option parser,
    before any of the verb's imports (the registries load with the CLI)."""
    r = subprocess.run([sys.executable, "-m", "tetrapipe", *args], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "is not one of" in r.stderr and "Traceback" not in r.stderr


def test_cli_import_leaves_out_prefect_and_torch():
    """The CLI module loads the registries but not Prefect, torch or Mitsuba, so choices
    are checked in a fraction of a second."""
    code = ("import os, sys, tetrapipe.flows.cli; "
            "print(sorted(m for m in ('prefect', 'torch', 'mitsuba', 'trimesh') if m in sys.modules), "
            "os.environ.get('DO_NOT_TRACK'), os.environ.get('PREFECT_SERVER_ANALYTICS_ENABLED'))")
    env = {k: v for k, v in os.environ.items()
           if k not in ("DO_NOT_TRACK", "PREFECT_API_URL", "PREFECT_SERVER_ANALYTICS_ENABLED")}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env=env)
    assert r.returncode == 0, r.stderr
    # and the telemetry switches are set before Prefect is ever imported
    assert r.stdout.split() == ["[]", "1", "false"]


def test_cli_builds_keep_fit_logs_off_the_console(prefect_harness):
    """A CLI build's terminal gets one line a shape: the fit logs (tagged by _show_log) are
    filtered from Prefect's console handlers while it runs, and only then."""
    from tetrapipe.flows.build import FIT_LOG_RECORD
    from tetrapipe.flows.build_cli import _prefect_console_handlers, fit_logs_off_console

    handlers = _prefect_console_handlers()
    assert handlers
    fit = logging.makeLogRecord({"msg": "it 20/50", FIT_LOG_RECORD: True})
    other = logging.makeLogRecord({"msg": "a/b fitted in 3 s"})
    with fit_logs_off_console():
        assert all(not h.filter(fit) and h.filter(other) for h in handlers)
    assert all(h.filter(fit) for h in handlers)
