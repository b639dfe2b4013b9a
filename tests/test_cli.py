"""The `tetrapipe` command line: --help everywhere, fit end to end, errors as exit 2."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tetrapipe.flows.cli import app

runner = CliRunner()


def _commands():
    import typer.main

    return sorted(typer.main.get_command(app).commands)


def test_every_command_has_help():
    cmds = _commands()
    assert {"toy", "discover", "inspect", "grid", "fit", "demo"} <= set(cmds)
    for name in cmds:
        res = runner.invoke(app, [name, "--help"])
        assert res.exit_code == 0, (name, res.output)
        assert "Usage" in res.output


def test_console_script_is_installed():
    """The installed `tetrapipe` entry point (pyproject [project.scripts]) itself, not
    `python -m tetrapipe.flows.cli`, which would not see a broken entry point."""
    exe = Path(sys.executable).with_name("tetrapipe")
    assert exe.is_file(), f"no console script {exe}: pip install -e . first"
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert all(verb in out.stdout for verb in ("build", "status", "fit", "deploy"))
    ver = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=120)
    assert ver.returncode == 0 and ver.stdout.startswith("tetrapipe ")


def test_grid_and_discover(tmp_path, toy_tree_bad):
    res = runner.invoke(app, ["grid", "16", "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0
    info = json.loads(res.stdout)
    assert info["resolution"] == 16 and info["vertices"] > 700
    assert runner.invoke(app, ["grid", "18"]).exit_code == 2       # not divisible by 4
    res = runner.invoke(app, ["discover", str(toy_tree_bad), "--json"])
    rows = [json.loads(line) for line in res.stdout.splitlines()]
    assert {r["model_id"] for r in rows} >= {"toy_chair_0", "toy_missing_0"}
    assert next(r for r in rows if r["model_id"] == "toy_missing_0")["path"] is None


@pytest.mark.slow
def test_fit_writes_a_record_and_prints_meta(tmp_path, procedural_meshes):
    mesh = procedural_meshes["chair"]
    out = tmp_path / "rec"
    res = subprocess.run([sys.executable, "-m", "tetrapipe.flows.cli", "fit", str(mesh), str(out),
                          "--preset", "smoke", "--resolution", "16", "--json"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    meta = json.loads(res.stdout)                      # stdout holds exactly meta.json
    assert meta == json.loads((out / "meta.json").read_text())
    assert {"sample.npz", "meta.json", "mesh.ply", "preview.png"} <= {p.name for p in out.iterdir()}
    assert meta["grid"]["resolution"] == 16 and meta["config"]["seed"] == 0
    assert str(mesh) in meta["source_files"] and len(meta["source_files"]) >= 3  # obj, mtl, png
    assert "chamfer_l1" in meta["metrics"] and "chamfer_l1" in meta["metrics"]["oracle"]
    with np.load(out / "sample.npz") as z:
        assert z["sdf"].shape == (meta["grid"]["num_vertices"],)
        assert z["deform"].shape == (meta["grid"]["num_vertices"], 3)
    assert "fitted" in res.stderr                      # progress and logs on stderr


def test_fit_of_a_bad_mesh_exits_2_with_reason(tmp_path):
    bad = tmp_path / "bad.obj"
    bad.write_bytes(b"\x00\x01garbage\xff" * 50)
    res = subprocess.run([sys.executable, "-m", "tetrapipe.flows.cli", "fit", str(bad), str(tmp_path / "o"),
                          "--preset", "smoke"], capture_output=True, text=True)
    assert res.returncode == 2
    assert "unreadable" in res.stderr and str(bad) in res.stderr
    assert not (tmp_path / "o" / "meta.json").exists()
    res = runner.invoke(app, ["fit", str(bad), str(tmp_path / "o"), "--preset", "nope"])
    assert res.exit_code == 2
