"""One import namespace (issue 23): the wheel installs `tetrapipe` alone at top level, the bare
names `pipeline`, `fitting`, `diffusion`, `flows`, `toydata` are not importable outside the checkout,
`python -m tetrapipe` and `tetrapipe.__version__` work, and the pytest plugin's fixtures work
in a user's project that has a `flows` package of its own."""
from __future__ import annotations

import ast
import os
import subprocess
import sys
import textwrap
import zipfile
from importlib.metadata import version
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SUBPACKAGES = ("pipeline", "fitting", "diffusion", "flows", "toydata")


def _run(args, cwd, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": ""}    # nothing but the installed package
    return subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=kw.pop("timeout", 300), **kw)


def _source_packages() -> set[str]:
    """Dotted names of every package folder of the four sub-packages, under the namespace."""
    out = set()
    for sub in SUBPACKAGES:
        for init in (ROOT / sub).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT)
            out.add(".".join(("tetrapipe", *rel.parts)))
    return out


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    dest = tmp_path_factory.mktemp("wheel")
    r = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
              "-q", "-w", str(dest), str(ROOT)], cwd=dest)
    assert r.returncode == 0, r.stderr[-2000:]
    (whl,) = dest.glob("tetrapipe-*.whl")
    return whl


@pytest.mark.slow
def test_wheel_holds_only_the_namespace(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/", 1)[0] for n in names}
    dist_info = {t for t in tops if t.endswith(".dist-info")}
    assert tops - dist_info == {"tetrapipe"}, sorted(tops)
    # every package folder of the source is in the wheel, with its modules
    in_wheel = {n.rsplit("/", 1)[0].replace("/", ".") for n in names if n.endswith("/__init__.py")}
    assert _source_packages() | {"tetrapipe"} <= in_wheel
    for sub in SUBPACKAGES:
        for f in (ROOT / sub).rglob("*.py"):
            assert f"tetrapipe/{f.relative_to(ROOT).as_posix()}" in names, f
    # entry points name the namespace
    (ep,) = [n for n in names if n.endswith("entry_points.txt")]
    text = zipfile.ZipFile(wheel).read(ep).decode()
    assert "tetrapipe = tetrapipe.flows.cli:main" in text
    assert "tetrapipe = tetrapipe.flows.testing" in text
    assert "flows.cli" not in text.replace("tetrapipe.flows.cli", "")


def test_bare_names_fail_outside_the_checkout(tmp_path):
    code = textwrap.dedent("""
        import importlib, sys
        bad = []
        for name in ("pipeline", "fitting", "diffusion", "flows", "toydata"):
            try:
                importlib.import_module(name)
                bad.append(name)
            except ImportError:
                pass
        import tetrapipe, tetrapipe.flows.cli, tetrapipe.pipeline.grid
        print(" ".join(bad) or "none", tetrapipe.__version__)
    """)
    r = _run([sys.executable, "-c", code], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    bad, ver = r.stdout.split()
    assert bad == "none"
    assert ver == version("tetrapipe")
    # python -m tetrapipe is the CLI
    r = _run([sys.executable, "-m", "tetrapipe", "--version"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"tetrapipe {version('tetrapipe')}"


def test_plugin_fixtures_beside_a_users_flows_package(tmp_path):
    """A Prefect user's project keeps its flows in `flows/`: our pytest plugin loads in their
    pytest session, its fixtures work, and their `flows` is theirs."""
    (tmp_path / "flows").mkdir()
    (tmp_path / "flows" / "__init__.py").write_text("OWNER = 'user'\n")
    (tmp_path / "test_user.py").write_text(textwrap.dedent("""
        import flows

        def test_own_flows_and_our_fixture(smoke_config, procedural_meshes):
            assert flows.OWNER == "user"
            assert smoke_config.resolution == 16
            assert set(procedural_meshes) == {"airplane", "car", "chair", "motorbike"}
            assert all(p.is_file() for p in procedural_meshes.values())
    """))
    r = _run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_user.py"],
             cwd=tmp_path)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "1 passed" in r.stdout


def _bare_imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), str(path))
    bad = []
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        bad += [f"{path.relative_to(ROOT)}:{node.lineno}: {n}" for n in names
                if n.split(".")[0] in SUBPACKAGES]
    return bad


def test_no_source_file_imports_a_bare_name():
    """Inside the checkout the bare folders are on sys.path (cwd): a stray `from flows...`
    would load a second copy of a module there, and fail for every installed user."""
    files = [f for d in (*SUBPACKAGES, "tetrapipe", "tests", "bench", "scripts")
             for f in (ROOT / d).rglob("*.py") if "results" not in f.parts]
    assert len(files) > 100
    bad = [b for f in files for b in _bare_imports(f)]
    assert not bad, bad
