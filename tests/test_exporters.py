"""The exporters registry (issue 25, item 4): `tetrapipe.pipeline.export.EXPORTERS` is where
`export --format` and `import --format` get their choices, help and functions, and a new
format needs one file plus one registration.

The CLI reads the registry when it is imported (its choices are typer Literals), so the new
format is registered in a fresh interpreter before `tetrapipe.flows.cli` loads, as an entry in
EXPORTERS' literal would be."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tetrapipe.pipeline.export import (
    EXPORTERS,
    Exporter,
    format_help,
    import_formats,
    td,
    td_export,
)

ROOT = Path(__file__).resolve().parents[1]

# the one file of a new format: writes DEST/listing.json of what it was called with
TOY_EXPORTER = '''
import json
from pathlib import Path


class Result(list):
    def __init__(self, paths, summary):
        super().__init__(paths)
        self.summary = summary


def export(out, dest, *, include_low_quality, split, progress, command):
    out, dest = Path(out), Path(dest)
    if not out.is_dir():
        raise FileNotFoundError(f"{out}: no such folder")
    names = sorted(p.name for p in out.iterdir())
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "listing.json").write_text(json.dumps(
        {"names": names, "split": split, "include_low_quality": include_low_quality,
         "command": command}))
    progress(len(names), len(names))
    return Result([dest / "listing.json"], {
        "written": len(names), "splits": {split or "all": {"": len(names)}}, "warnings": [],
        "low_quality_included": 0, "skipped_low_quality": 0, "skipped_failed": 0,
        "not_done": {}})
'''

# the one registration, made before the CLI loads
RUN_CLI = '''
import sys
from tetrapipe.pipeline.export import EXPORTERS, Exporter
if sys.argv[1] == "register":
    EXPORTERS["toyfmt"] = Exporter(name="toyfmt", description="a listing of OUT's entries",
                                   layout="toy listing", export="toy_exporter:export")
from tetrapipe.flows.cli import main
sys.argv = ["tetrapipe", *sys.argv[2:]]
main()
'''


def _cli(tmp_path: Path, register: bool, *args) -> subprocess.CompletedProcess:
    (tmp_path / "toy_exporter.py").write_text(TOY_EXPORTER)
    (tmp_path / "run_cli.py").write_text(RUN_CLI)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(tmp_path)]),
           "COLUMNS": "200"}
    return subprocess.run([sys.executable, str(tmp_path / "run_cli.py"),
                           "register" if register else "plain", *map(str, args)],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)


def _text(help_text: str) -> str:
    """--help as one line of words (rich's panel borders and wrapping removed)."""
    return " ".join(help_text.replace("\u2502", " ").split())


def test_td_is_registered_with_its_driver_and_codec():
    e = EXPORTERS["td"]
    assert e.export_function() is td_export.export_td
    assert e.import_function() is td.import_td
    assert e.options == {"td_grid", "merge_all_csv", "hierarchy"}
    assert "td" in import_formats()
    assert format_help(["td"]).startswith("td: TetraDiffusion's layout (")
    # the old import path is the same module (users import it; monkeypatching reaches it)
    from tetrapipe.pipeline import td as old
    assert old is td


def test_an_exporter_registered_in_code_is_callable_without_the_cli(tmp_path, monkeypatch):
    """Registration is a dict entry; the callable form needs no module path."""
    seen = {}

    def export(out, dest, **kw):
        seen.update(out=out, dest=dest, **kw)
        return []

    monkeypatch.setitem(EXPORTERS, "inline", Exporter("inline", "inline", "inline", export))
    assert EXPORTERS["inline"].export_function() is export
    assert EXPORTERS["inline"].import_function() is None
    assert "inline" not in import_formats()
    EXPORTERS["inline"].export_function()(tmp_path, tmp_path / "d", split="train")
    assert seen["split"] == "train"


def test_a_new_format_is_one_file_plus_one_registration(tmp_path):
    out, dest = tmp_path / "out", tmp_path / "dest"
    out.mkdir()
    (out / "manifest.jsonl").write_text("")
    (out / "b").mkdir()

    # listed in --help with its description, beside td
    r = _cli(tmp_path, True, "export", "--help")
    assert r.returncode == 0, r.stderr
    assert "toyfmt: a listing of OUT's entries" in _text(r.stdout)
    assert "td: TetraDiffusion's layout" in _text(r.stdout)

    # run through the CLI with the common options
    r = _cli(tmp_path, True, "export", out, dest, "--format", "toyfmt", "--split", "train",
             "--include-low-quality", "--no-progress")
    assert r.returncode == 0, r.stderr
    doc = json.loads((dest / "listing.json").read_text())
    assert doc["names"] == ["b", "manifest.jsonl"]
    assert doc["split"] == "train" and doc["include_low_quality"] is True
    assert doc["command"].startswith("tetrapipe export ")
    assert f"2 samples written under {dest} (toy listing; train 2)" in r.stderr

    # TD's own options are refused for it (exit 2, nothing called)
    r = _cli(tmp_path, True, "export", out, tmp_path / "d2", "--format", "toyfmt",
             "--merge-all-csv", tmp_path / "all.csv", "--no-progress")
    assert r.returncode == 2 and "--merge-all-csv does not apply to --format toyfmt" in r.stderr
    assert not (tmp_path / "d2").exists()
    # its errors are the CLI's exit 2, as td's are
    r = _cli(tmp_path, True, "export", tmp_path / "nowhere", tmp_path / "d3", "--format",
             "toyfmt", "--no-progress")
    assert r.returncode == 2 and "no such folder" in r.stderr

    # no importer: `import --format toyfmt` is not a choice
    r = _cli(tmp_path, True, "import", out, tmp_path / "imp", "--format", "toyfmt", "--grid",
             tmp_path / "run_cli.py")
    assert r.returncode == 2 and "toyfmt" in r.stderr and not (tmp_path / "imp").exists()

    # unregistered, the same command is a bad --format: the registry is the only source
    r = _cli(tmp_path, False, "export", out, tmp_path / "d4", "--format", "toyfmt")
    assert r.returncode == 2 and "toyfmt" in r.stderr and not (tmp_path / "d4").exists()
    r = _cli(tmp_path, False, "export", "--help")
    assert "toyfmt" not in r.stdout
