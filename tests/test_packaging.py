"""Packaging metadata (issue 23): every third-party package the code imports is declared in
pyproject's [project].dependencies, the licence metadata names the LICENSE file that is there,
and CITATION.cff is valid CFF 1.2.0 that cites the project and TetraDiffusion."""
from __future__ import annotations

import ast
import importlib.metadata as md
import re
import sys
import tomllib
from pathlib import Path

import pytest
import yaml
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
SOURCE_DIRS = ("pipeline", "fitting", "diffusion", "flows", "toydata", "tetrapipe")
# imports that need not be in [project].dependencies, each with the one module allowed to
# make it and why
EXEMPT = {
    # the pytest11 plugin: pytest imports it, so pytest is there whenever it runs (declared
    # in the dev extra)
    "pytest": {"flows/testing.py"},
}


@pytest.fixture(scope="module")
def project() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def _is_optional(node: ast.AST, parents: dict) -> bool:
    """Inside `try: ... except ImportError/ModuleNotFoundError` (an optional import)."""
    child, p = node, parents.get(node)
    while p is not None:
        if isinstance(p, ast.Try) and child in p.body:
            for h in p.handlers:
                names = [h.type] if not isinstance(h.type, ast.Tuple) else h.type.elts
                if any(isinstance(n, ast.Name) and n.id in ("ImportError", "ModuleNotFoundError")
                       for n in names):
                    return True
        child, p = p, parents.get(p)
    return False


def imported_top_names(dirs=SOURCE_DIRS, root: Path = ROOT) -> dict[str, dict[str, set[str]]]:
    """{"required"|"optional": {top-level import name: {files}}} of absolute imports in the
    package's source (symlinked folders not followed twice)."""
    out: dict[str, dict[str, set[str]]] = {"required": {}, "optional": {}}
    seen = set()
    for d in dirs:
        for path in sorted((root / d).rglob("*.py")):
            real = path.resolve()
            if real in seen or "__pycache__" in path.parts:
                continue
            seen.add(real)
            tree = ast.parse(path.read_text(), filename=str(path))
            parents = {c: p for p in ast.walk(tree) for c in ast.iter_child_nodes(p)}
            for node in ast.walk(tree):
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                else:
                    continue
                kind = "optional" if _is_optional(node, parents) else "required"
                for n in names:
                    rel = real.relative_to(root.resolve()).as_posix()
                    out[kind].setdefault(n.split(".")[0], set()).add(rel)
    return out


def third_party(names: dict[str, set[str]]) -> dict[str, set[str]]:
    """Import name -> the distributions that provide it, for the names that are neither the
    standard library nor tetrapipe itself; a name no installed distribution provides fails."""
    dists = md.packages_distributions()
    out = {}
    for name in sorted(names):
        if name in sys.stdlib_module_names or name in ("tetrapipe", "__future__"):
            continue
        provided = {canonicalize_name(d) for d in dists.get(name, ())}
        assert provided, (f"`import {name}` ({', '.join(sorted(names[name]))}): no installed "
                          f"distribution provides it")
        out[name] = provided - {"tetrapipe"}
    return out


def declared(reqs: list[str]) -> set[str]:
    return {canonicalize_name(Requirement(r).name) for r in reqs}


def undeclared(imports: dict[str, set[str]], names: dict[str, set[str]], deps: set[str]) -> list[str]:
    """The imports none of whose distributions is declared, exemptions applied."""
    bad = []
    for name, dists in sorted(imports.items()):
        if dists & deps:
            continue
        if name in EXEMPT and names[name] <= EXEMPT[name]:
            continue
        bad.append(f"{name} (distribution {' or '.join(sorted(dists))}; imported in "
                   f"{', '.join(sorted(names[name]))})")
    return bad


def test_every_imported_package_is_declared(project):
    found = imported_top_names()
    imports = third_party(found["required"])
    # the scan sees the packages that the code is known to use
    assert {"torch", "numpy", "mitsuba", "prefect", "igl", "PIL"} <= set(imports), sorted(imports)
    bad = undeclared(imports, found["required"], declared(project["dependencies"]))
    assert not bad, "imported but not in [project].dependencies: " + "; ".join(bad)
    # an optional import (try/except ImportError) is declared in some extra, or by the core
    extras = set().union(*(declared(v) for v in project.get("optional-dependencies", {}).values()))
    opt = third_party({k: v for k, v in found["optional"].items() if k not in found["required"]})
    bad = undeclared(opt, found["optional"], declared(project["dependencies"]) | extras)
    assert not bad, "optional imports in no extra: " + "; ".join(bad)


def test_the_scan_catches_an_undeclared_import(tmp_path):
    """Not a no-op: a module importing rich, with rich undeclared, is reported; with it
    declared, or inside try/except ImportError, it is not required."""
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "a.py").write_text(
        "import os\nfrom rich.console import Console\nimport numpy.linalg\nfrom . import b\n"
        "try:\n    import yaml\nexcept ImportError:\n    yaml = None\n")
    found = imported_top_names(("pkg",), tmp_path)
    assert set(found["required"]) == {"os", "rich", "numpy"}
    assert set(found["optional"]) == {"yaml"}
    imports = third_party(found["required"])
    assert set(imports) == {"rich", "numpy"}
    assert [b.split()[0] for b in undeclared(imports, found["required"], {"numpy"})] == ["rich"]
    assert undeclared(imports, found["required"], {"numpy", "rich"}) == []


def test_licence_metadata_and_file(project):
    assert project["license"] == "GPL-3.0-or-later"
    files = project["license-files"]
    for f in files:
        assert (ROOT / f).is_file(), f"license-files names {f}, which is not there"
    text = (ROOT / "LICENSE").read_text()
    assert text.lstrip().startswith("GNU GENERAL PUBLIC LICENSE") and "Version 3, 29 June 2007" in text
    assert "How to Apply These Terms to Your New Programs" in text      # the whole text
    # PEP 639: an SPDX expression replaces the licence classifiers; setuptools refuses both
    assert not [c for c in project.get("classifiers", []) if c.startswith("License ::")]
    build = tomllib.loads((ROOT / "pyproject.toml").read_text())["build-system"]["requires"]
    (st,) = [Requirement(r) for r in build if Requirement(r).name == "setuptools"]
    assert st.specifier.contains("77") and not st.specifier.contains("76.9"), \
        "license = 'SPDX' and license-files need setuptools >= 77"
    assert project["authors"] and all(a.get("name") or a.get("email") for a in project["authors"])
    urls = project["urls"]
    assert urls and all(re.match(r"https://[\w.-]+/", u) for u in urls.values())
    assert "example" not in " ".join(urls.values())


def test_citation_cff_is_valid_and_cites_tetradiffusion():
    doc = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    # CFF 1.2.0's required keys and types (cffconvert --validate checks the whole schema)
    assert doc["cff-version"] == "1.2.0"
    for key in ("message", "title", "authors"):
        assert doc.get(key), f"CITATION.cff lacks {key}"
    assert doc["type"] == "software"
    assert all(isinstance(a, dict) and (a.get("name") or a.get("family-names"))
               for a in doc["authors"])
    assert doc["license"] == tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["license"]
    from tetrapipe import __version__
    assert str(doc["version"]) == __version__
    papers = [r for r in doc.get("references", []) if "TetraDiffusion" in r.get("title", "")]
    assert len(papers) == 1, "CITATION.cff should reference the TetraDiffusion paper"
    td = papers[0]
    assert td["type"] == "conference-paper" and td["year"] == 2024
    assert [a["family-names"] for a in td["authors"]] == ["Kalischek", "Peters", "Wegner",
                                                          "Schindler"]
    assert "ECCV" in td["collection-title"] + td["conference"]["name"]
    for ref in doc.get("references", []):
        for key in ("type", "title", "authors"):
            assert ref.get(key), f"a reference lacks {key}"
