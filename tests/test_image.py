"""The images contain the whole package (issue 23), checked where CI can, without an engine:
the build context is what the .dockerignore rules admit (Docker's pattern semantics,
implemented here), the wheel stage's COPY lines are replayed on exactly those files, the wheel
built from that copy holds what a wheel of the checkout holds, and, installed into a fresh
venv (third-party packages from this project's venv, tetrapipe only from the wheel), every
module imports, the bare names `flows` / `pipeline` / `fitting` / `diffusion` do not, every
command answers --help, and `tetrapipe deploy` registers every deployment on a temporary
Prefect server. The old Dockerfile (no diffusion/, no tetrapipe/) fails here.

README "Running as a service" (Docker) says how the image itself was built and run.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import textwrap
import time
import urllib.request
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
DOCKERFILES = ("Dockerfile", "Dockerfile.gpu")
IGNORE_FILES = (DOCKER / "Dockerfile.dockerignore", DOCKER / "Dockerfile.gpu.dockerignore",
                ROOT / ".dockerignore")
SUBPACKAGES = ("pipeline", "fitting", "diffusion", "flows", "toydata")
VENV_PY = Path(sys.executable)


# ----------------------------------------------------------------------------- .dockerignore
def _compile(pattern: str) -> re.Pattern:
    """A .dockerignore pattern as a regular expression, as moby/patternmatcher compiles it:
    `*` any run of non-separators, `?` one non-separator, `**` any number of directories
    (zero included), `[...]` a character class, `\\` escapes the next character."""
    out, i = "^", 0
    while i < len(pattern):
        c = pattern[i]
        if c == "*":
            if pattern[i + 1:i + 2] == "*":
                i += 1
                if pattern[i + 1:i + 2] == "/":
                    i += 1
                if i + 1 >= len(pattern):          # "**" at the end: everything below
                    out += ".*" if out == "^" else "(/.*)?"
                else:
                    out += "(.*/)?"
            else:
                out += "[^/]*"
        elif c == "?":
            out += "[^/]"
        elif c == "[":
            j = pattern.find("]", i + 1)
            if j < 0:
                raise ValueError(f"bad .dockerignore pattern {pattern!r}: unclosed [")
            out += pattern[i:j + 1]           # passed to the regex as is, like Docker
            i = j
        elif c == "\\":
            i += 1
            if i >= len(pattern):
                raise ValueError(f"bad .dockerignore pattern {pattern!r}: trailing backslash")
            out += re.escape(pattern[i])
        else:
            out += re.escape(c)
        i += 1
    return re.compile(out + "$")


class DockerIgnore:
    """The rules of one .dockerignore file. `excluded(path)` is Docker's
    MatchesOrParentMatches: a pattern matches a path or any of its parent directories, `!`
    patterns re-include, and the last pattern that matches wins."""

    def __init__(self, text: str):
        self.rules: list[tuple[bool, str, re.Pattern]] = []   # (negated, pattern, regex)
        for line in text.splitlines():
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            neg = line.startswith("!")
            if neg:
                line = line[1:].strip()
            pat = os.path.normpath(line).replace(os.sep, "/")
            if len(pat) > 1 and pat.startswith("/"):
                pat = pat[1:]
            if pat == ".":
                continue
            self.rules.append((neg, pat, _compile(pat)))

    @classmethod
    def read(cls, path: Path) -> "DockerIgnore":
        return cls(path.read_text())

    def excluded(self, path: str) -> bool:
        parts = path.split("/")
        parents = ["/".join(parts[:i]) for i in range(1, len(parts))]
        matched = False
        for neg, _, rx in self.rules:
            if neg != matched:     # an exclusion rule cannot change an unmatched path, and so on
                continue
            if rx.match(path) or any(rx.match(p) for p in parents):
                matched = not neg
        return matched

    def may_include_below(self, dirpath: str) -> bool:
        """Whether a `!` rule could re-include something under an excluded directory (the
        walk prunes the rest, as Docker's context walk does)."""
        dparts = dirpath.split("/")
        for neg, pat, _ in self.rules:
            if not neg:
                continue
            pparts = pat.split("/")
            ok = True
            for k in range(min(len(pparts), len(dparts))):
                if "**" in pparts[k]:
                    break
                if not _compile(pparts[k]).match(dparts[k]):
                    ok = False
                    break
            if ok:
                return True
        return False


def context_files(root: Path, rules: DockerIgnore) -> list[str]:
    """Paths (relative, '/'-separated) of the files and symlinks of the build context: what
    the engine sends, directories walked without following symlinks."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        rel = Path(dirpath).relative_to(root).as_posix()
        rel = "" if rel == "." else rel + "/"
        keep = []
        for d in sorted(dirnames):
            p = rel + d
            if (root / p).is_symlink():
                filenames.append(d)           # a link to a directory is one context entry
            elif not rules.excluded(p) or rules.may_include_below(p):
                keep.append(d)
        dirnames[:] = keep
        for f in sorted(filenames):
            p = rel + f
            if not rules.excluded(p):
                out.append(p)
    return sorted(out)


# ----------------------------------------------------------------------------- Dockerfiles
def stages(path: Path) -> list[dict]:
    """The stages of a Dockerfile: {"from", "name", "ins": [(INSTRUCTION, args)]}; lines
    joined at backslash continuations, comments dropped."""
    text = re.sub(r"\\\n", " ", path.read_text())
    out: list[dict] = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        ins, _, rest = line.partition(" ")
        ins, rest = ins.upper(), rest.strip()
        if ins == "FROM":
            m = re.match(r"(?:--\S+\s+)*(\S+)(?:\s+AS\s+(\S+))?$", rest, re.I)
            out.append({"from": m.group(1), "name": m.group(2), "ins": []})
        elif out:
            out[-1]["ins"].append((ins, rest))
        elif ins != "ARG":
            raise AssertionError(f"{path.name}: {ins} before the first FROM")
    return out


def wheel_stage(path: Path) -> dict:
    """The stage that takes the package from the build context (the wheel stage; in the
    Dockerfile before issue 23, the one stage, which installed the copied tree)."""
    found = [s for s in stages(path) if context_copies(s)]
    assert len(found) == 1, f"{path.name}: one stage should copy the build context ({len(found)})"
    return found[0]


def context_copies(stage: dict) -> list[tuple[list[str], str, str]]:
    """(sources, destination, WORKDIR at that point) of each COPY from the build context."""
    workdir, out = "/", []
    for ins, args in stage["ins"]:
        if ins == "WORKDIR":
            workdir = os.path.join(workdir, args)
        elif ins in ("COPY", "ADD"):
            parts = args.split()
            flags = [p for p in parts if p.startswith("--")]
            if any(f.startswith("--from") for f in flags):
                continue
            assert ins == "COPY", f"use COPY, not ADD, for build-context files: {args}"
            paths = [p for p in parts if not p.startswith("--")]
            out.append((paths[:-1], paths[-1], workdir))
    return out


def replay_copies(stage: dict, context: list[str], root: Path, dest_root: Path) -> None:
    """Do what the stage's COPY lines do, from `context` (the admitted files of root) into
    dest_root (the image's /): a directory source copies its contents, a file source goes
    to dest (a directory when it ends in / or there are several sources); symlinks stay links.
    A source that matches nothing in the context fails, as the build would."""
    ctx = set(context)
    for srcs, dest, workdir in context_copies(stage):
        target = os.path.join(workdir, dest)
        for src in srcs:
            if any(c in src for c in "*?["):
                raise AssertionError(f"COPY {src}: wildcards are not replayed by this test")
            s = os.path.normpath(src).lstrip("/")
            if s in ctx:
                to = os.path.join(target, os.path.basename(s)) \
                    if dest.endswith("/") or len(srcs) > 1 else target
                pairs = [(s, to)]
            else:
                below = [f for f in context if f.startswith(s + "/")]
                assert below, (f"COPY {src}: not in the build context (missing, or excluded by "
                               f".dockerignore)")
                pairs = [(f, os.path.join(target, f[len(s) + 1:])) for f in below]
            for f, to in pairs:
                out = dest_root / to.lstrip("/")
                out.parent.mkdir(parents=True, exist_ok=True)
                srcp = root / f
                if srcp.is_symlink():
                    if out.is_symlink() or out.exists():
                        out.unlink()
                    os.symlink(os.readlink(srcp), out)
                else:
                    shutil.copy2(srcp, out)


def workdir_of_wheel_build(stage: dict) -> str:
    """Where the stage builds or installs the package: the WORKDIR of its `pip wheel` step,
    else of the first RUN after its last COPY from the build context."""
    workdir, copied, first_run = "/", 0, None
    n_copies = len(context_copies(stage))
    for ins, args in stage["ins"]:
        if ins == "WORKDIR":
            workdir = os.path.join(workdir, args)
        elif ins == "COPY" and "--from" not in args:
            copied += 1
        elif ins == "RUN":
            if re.search(r"pip wheel\b", args):
                return workdir
            if copied == n_copies and first_run is None:
                first_run = workdir
    assert first_run, "no RUN after the COPY lines"
    return first_run


def stage_package(dockerfile: Path, dest: Path) -> Path:
    """The folder the wheel stage of `dockerfile` builds in, made from exactly the files the
    engine would send and the stage would copy. Returns that folder."""
    rules = DockerIgnore.read(DOCKER / f"{dockerfile.name}.dockerignore")
    stage = wheel_stage(dockerfile)
    replay_copies(stage, context_files(ROOT, rules), ROOT, dest)
    return dest / workdir_of_wheel_build(stage).lstrip("/")


# ----------------------------------------------------------------------------- fast checks
def test_matcher_follows_dockers_documented_examples():
    # docs.docker.com, "Build context", .dockerignore: each example of the reference
    r = DockerIgnore("*/temp*\n*/*/temp*\ntemp?\n")
    assert r.excluded("somedir/temporary.txt") and r.excluded("somedir/temp")
    assert r.excluded("somedir/subdir/temporary.txt") and r.excluded("tempa")
    assert not r.excluded("temporary.txt") and not r.excluded("a/b/c/temp.txt")
    r = DockerIgnore("**/*.go\n")
    assert r.excluded("main.go") and r.excluded("a/b/c.go") and not r.excluded("a/go.mod")
    # exceptions and last-match-wins
    r = DockerIgnore("*.md\n!README*.md\nREADME-secret.md\n")
    assert r.excluded("CHANGES.md") and not r.excluded("README.md")
    assert r.excluded("README-secret.md")
    r = DockerIgnore("*.md\nREADME-secret.md\n!README*.md\n")
    assert not r.excluded("README-secret.md") and not r.excluded("README.md")
    # a parent directory's match applies to everything below it; `!dir/` re-includes it
    r = DockerIgnore("*\n!pipeline/\n**/__pycache__\n")
    assert r.excluded(".venv/bin/python") and r.excluded("docker/.env")
    assert not r.excluded("pipeline/grid.py") and not r.excluded("pipeline/a/b.py")
    assert r.excluded("pipeline/__pycache__/grid.cpython-311.pyc")
    assert r.excluded("__pycache__/x.pyc")            # ** matches zero directories
    assert r.may_include_below("pipeline") and not r.may_include_below(".venv")
    # ? is one character, never a separator; leading / and ./ are the context root
    r = DockerIgnore("a?c\n/b/*.txt\n./c\n")
    assert r.excluded("abc") and not r.excluded("a/c") and not r.excluded("abbc")
    assert r.excluded("b/x.txt") and not r.excluded("b/x/y.txt") and r.excluded("c/d")
    r = DockerIgnore("data/[0-9]*\n")
    assert r.excluded("data/1.npz") and not r.excluded("data/x.npz")


def _rules(path: Path) -> list[tuple[bool, str]]:
    return [(neg, pat) for neg, pat, _ in DockerIgnore.read(path).rules]


def test_ignore_files_agree():
    """BuildKit and podman read docker/<Dockerfile>.dockerignore, Docker's legacy builder
    only ./.dockerignore: all three hold the same rules, so every engine sends the same."""
    first = _rules(IGNORE_FILES[0])
    assert first, f"{IGNORE_FILES[0]} has no rules"
    for f in IGNORE_FILES[1:]:
        assert _rules(f) == first, f"{f.relative_to(ROOT)} differs from {IGNORE_FILES[0].name}"


def _source_files() -> set[str]:
    """The checkout's own files (tracked and untracked, not git-ignored)."""
    r = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                       cwd=ROOT, capture_output=True, text=True, check=True)
    return {p for p in r.stdout.split("\0")
            if p and ((ROOT / p).is_symlink() or (ROOT / p).is_file())}


@pytest.mark.parametrize("dockerfile", DOCKERFILES)
def test_context_is_exactly_the_copy_sources(dockerfile):
    """The context holds the package (every source file of the namespace, metadata,
    licence) and nothing else: no venv, outputs, secrets or caches; every file of it is
    copied by the wheel stage, and the stage copies the four sub-packages and tetrapipe/."""
    df = DOCKER / dockerfile
    rules = DockerIgnore.read(DOCKER / f"{dockerfile}.dockerignore")
    ctx = context_files(ROOT, rules)
    copies = context_copies(wheel_stage(df))
    sources = {os.path.normpath(s) for srcs, _, _ in copies for s in srcs}
    assert sources >= {"pyproject.toml", "README.md", "LICENSE", "tetrapipe", *SUBPACKAGES}, \
        f"{dockerfile}: the wheel stage copies {sorted(sources)}"
    unused = [f for f in ctx if f not in sources and f.split("/", 1)[0] not in sources]
    assert not unused, f"{dockerfile}: in the context but never copied: {unused[:10]}"
    # every file of the package that the checkout has reaches the context, caches excepted
    want = {f for f in _source_files() if f.split("/", 1)[0] in sources
            and "__pycache__" not in f and not f.endswith(".pyc")}
    missing = sorted(want - set(ctx))
    assert not missing, f"{dockerfile}: excluded from the context: {missing[:10]}"
    assert not [f for f in ctx if f.startswith((".venv/", ".git/", "docker/", "tests/"))
                or f.endswith(".env")]
    # the other stage takes the wheel from this one, never the source
    final = stages(df)[-1]
    assert not context_copies(final), f"{dockerfile}: the image copies source files"
    assert any(i == "COPY" and "--from=" + (wheel_stage(df)["name"] or "") in a
               for i, a in final["ins"]), f"{dockerfile}: the image does not take the wheel"


def test_base_image_is_a_build_argument():
    for dockerfile, default in (("Dockerfile", "python:3.11-slim-bookworm"),
                                ("Dockerfile.gpu", "nvidia/cuda:")):
        text = (DOCKER / dockerfile).read_text()
        m = re.search(r"^ARG BASE_IMAGE=(\S+)", text, re.M)
        assert m and m.group(1).startswith(default), dockerfile
        assert {s["from"] for s in stages(DOCKER / dockerfile)} == {"${BASE_IMAGE}"}, dockerfile


def test_the_old_layout_fails(tmp_path):
    """The check is not a no-op: the Dockerfile and ignore file as they were before issue 23
    (pipeline/, fitting/, flows/; no diffusion/, no tetrapipe/) stage a tree that lacks
    tetrapipe.diffusion and the namespace, and no wheel builds from it."""
    old = tmp_path / "Dockerfile"
    old.write_text(textwrap.dedent("""\
        FROM python:3.11-slim-bookworm
        WORKDIR /opt/tetrapipe
        COPY pyproject.toml README.md ./
        COPY scripts/setup.sh scripts/setup.sh
        COPY pipeline/ pipeline/
        COPY fitting/ fitting/
        COPY flows/ flows/
        RUN bash scripts/setup.sh && pip wheel --no-deps -w /wheels .
        """))
    rules = DockerIgnore("*\n!pyproject.toml\n!README.md\n!scripts/setup.sh\n!pipeline/\n"
                         "!fitting/\n!flows/\n**/__pycache__\n**/*.pyc\n")
    replay_copies(wheel_stage(old), context_files(ROOT, rules), ROOT, tmp_path / "root")
    src = tmp_path / "root" / "opt" / "tetrapipe"
    assert (src / "pipeline" / "__init__.py").is_file() and (src / "scripts" / "setup.sh").is_file()
    assert not (src / "diffusion").exists() and not (src / "tetrapipe").exists()
    r = _build_wheel(src, tmp_path / "w", check=False)
    assert r.returncode != 0, "a wheel built from the old layout"
    assert re.search(r"package directory '(tetrapipe|diffusion)' does not exist",
                     r.stdout + r.stderr), r.stderr[-2000:]


# ----------------------------------------------------------------------------- the wheel
def _build_wheel(src: Path, dest: Path, check: bool = True) -> subprocess.CompletedProcess:
    """pip wheel of src with this venv's setuptools, offline."""
    dest.mkdir(parents=True, exist_ok=True)
    r = subprocess.run([str(VENV_PY), "-m", "pip", "wheel", "-q", "--no-deps",
                        "--no-build-isolation", "--no-index", "-w", str(dest), str(src)],
                       cwd=dest, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PIP_NO_INDEX": "1"})
    if check:
        assert r.returncode == 0, f"pip wheel {src}:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    return r


def _names(whl: Path) -> set[str]:
    return {n for n in zipfile.ZipFile(whl).namelist() if not n.endswith(".dist-info/RECORD")}


@pytest.fixture(scope="module")
def image_venv(tmp_path_factory):
    """(python, bin dir, wheel) of a fresh venv with the wheel built from the CPU
    Dockerfile's staged copy; third-party packages come from this project's venv through a
    .pth path line (its own .pth files, the editable tetrapipe finder among them, are not run)."""
    tmp = tmp_path_factory.mktemp("image")
    src = stage_package(DOCKER / "Dockerfile", tmp / "root")
    whl_dir = tmp / "wheel"
    _build_wheel(src, whl_dir)
    (whl,) = whl_dir.glob("tetrapipe-*.whl")
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True,
                   timeout=120)
    py = venv / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    deps = subprocess.run([str(VENV_PY), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    Path(site, "zz-project-venv-deps.pth").write_text(deps + "\n")
    r = subprocess.run([str(VENV_PY), "-m", "pip", "--python", str(py), "install", "-q",
                        "--no-deps", "--no-index", str(whl)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return py, venv / "bin", whl, tmp


def _clean_env(home: Path, **extra) -> dict:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("PREFECT_", "PYTHON", "VIRTUAL_ENV"))}
    env.update(PREFECT_HOME=str(home), PREFECT_SERVER_ANALYTICS_ENABLED="false",
               PREFECT_LOCAL_STORAGE_PATH=str(home / "storage"), PREFECT_UI_ENABLED="false",
               **extra)
    return env


def _run(args, cwd: Path, env: dict, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.slow
def test_gpu_image_stages_the_same_package(tmp_path):
    """Dockerfile.gpu's wheel stage copies the same files to the same places."""
    a = stage_package(DOCKER / "Dockerfile", tmp_path / "cpu")
    b = stage_package(DOCKER / "Dockerfile.gpu", tmp_path / "gpu")
    files = lambda d: sorted(p.relative_to(d).as_posix() for p in d.rglob("*")
                             if p.is_file() or p.is_symlink())
    assert files(a) == files(b) and files(a)
    for f in files(a):
        pa, pb = a / f, b / f
        assert (os.readlink(pa) == os.readlink(pb)) if pa.is_symlink() \
            else pa.read_bytes() == pb.read_bytes(), f


@pytest.mark.slow
def test_staged_wheel_equals_the_checkouts_wheel(image_venv, tmp_path):
    """The wheel the image installs holds what a wheel of the whole checkout holds."""
    _, _, whl, _ = image_venv
    full = tmp_path / "checkout"
    for f in _source_files():
        if f.split("/", 1)[0] in (".git", "tests", "bench", "docker", ".ci"):
            continue
        out = full / f
        out.parent.mkdir(parents=True, exist_ok=True)
        if (ROOT / f).is_symlink():
            os.symlink(os.readlink(ROOT / f), out)
        else:
            shutil.copy2(ROOT / f, out)
    _build_wheel(full, tmp_path / "w")
    (ref,) = (tmp_path / "w").glob("tetrapipe-*.whl")
    assert _names(whl) == _names(ref), (sorted(_names(ref) - _names(whl))[:10],
                                        sorted(_names(whl) - _names(ref))[:10])
    assert any(n.endswith("licenses/LICENSE") for n in _names(whl))
    meta = next(zipfile.ZipFile(whl).read(n).decode() for n in _names(whl)
                if n.endswith(".dist-info/METADATA"))
    assert "License-Expression: GPL-3.0-or-later" in meta and "License-File: LICENSE" in meta


IMPORT_ALL = textwrap.dedent("""
    import importlib, json, pkgutil, sys, sysconfig
    site = sysconfig.get_paths()["purelib"]
    import tetrapipe
    assert tetrapipe.__file__.startswith(site), tetrapipe.__file__
    names, bad = ["tetrapipe"], {}
    def onerror(name):
        bad[name] = "import failed while listing the package: " + repr(sys.exc_info()[1])
    for m in pkgutil.walk_packages(tetrapipe.__path__, "tetrapipe.", onerror=onerror):
        names.append(m.name)
    for name in names:
        try:
            mod = importlib.import_module(name)
            if not (getattr(mod, "__file__", "") or "").startswith(site):
                bad[name] = f"imported from {mod.__file__}, not the wheel"
        except BaseException as exc:
            bad[name] = f"{type(exc).__name__}: {exc}"
    bare = {}
    for name in ("flows", "pipeline", "diffusion", "fitting"):
        try:
            mod = importlib.import_module(name)
            bare[name] = getattr(mod, "__file__", None) or str(getattr(mod, "__path__", ""))
        except ImportError:
            pass
    import typer.main
    from tetrapipe.flows.cli import app
    commands = sorted(typer.main.get_command(app).commands)
    from tetrapipe.flows.deploy import FLOWS
    print(json.dumps({"modules": names, "bad": bad, "bare": bare, "commands": commands,
                      "flows": [f.flow_name for f in FLOWS]}))
""")


@pytest.fixture(scope="module")
def installed(image_venv):
    """What the fresh venv imports, run from a folder outside the checkout."""
    py, _, _, tmp = image_venv
    out = tmp / "outside"
    out.mkdir(exist_ok=True)
    r = _run([py, "-c", IMPORT_ALL], out, _clean_env(tmp / "home-imports"))
    assert r.returncode == 0, r.stderr[-4000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_every_module_imports_from_the_wheel(installed):
    mods = set(installed["modules"])
    assert {f"tetrapipe.{s}" for s in SUBPACKAGES} <= mods, sorted(mods)[:20]
    # every module file of the source tree is one of them
    for sub in SUBPACKAGES:
        for f in (ROOT / sub).rglob("*.py"):
            rel = f.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            assert ".".join(("tetrapipe", *parts)) in mods, f
    assert not installed["bad"], installed["bad"]
    assert not installed["bare"], f"bare top-level names import: {installed['bare']}"


@pytest.mark.slow
def test_every_command_answers_help(image_venv, installed):
    py, bindir, _, tmp = image_venv
    exe = bindir / "tetrapipe"
    assert exe.is_file(), "the wheel installed no tetrapipe console script"
    assert exe.read_text().splitlines()[0] == f"#!{py}", "console script of another python"
    assert len(installed["commands"]) >= 10, installed["commands"]
    env, out = _clean_env(tmp / "home-help"), tmp / "outside"
    for args in ([], *([c] for c in installed["commands"])):
        r = _run([exe, *args, "--help"], out, env, timeout=120)
        assert r.returncode == 0, f"tetrapipe {' '.join(args)} --help: {r.stderr[-2000:]}"
        assert "Usage" in r.stdout, r.stdout[:500]
    r = _run([py, "-m", "tetrapipe", "--version"], out, env)
    assert r.returncode == 0 and "0." in r.stdout + r.stderr, r.stderr[-1000:]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_deploy_registers_every_flow_on_a_temporary_server(image_venv, installed):
    """compose's register service: `tetrapipe deploy --pool P --source S --out O`, from the
    wheel's console script, against a real `prefect server start`."""
    py, bindir, _, tmp = image_venv
    home = tmp / "server-home"
    home.mkdir()
    port = _free_port()
    server_env = _clean_env(home, PREFECT_API_DATABASE_CONNECTION_URL=
                            f"sqlite+aiosqlite:///{home / 'prefect.db'}")
    log = open(tmp / "server.log", "w")
    server = subprocess.Popen([str(VENV_PY.with_name("prefect")), "server", "start", "--host",
                               "127.0.0.1", "--port", str(port)], env=server_env, stdout=log,
                              stderr=subprocess.STDOUT, start_new_session=True)
    api = f"http://127.0.0.1:{port}/api"
    try:
        deadline = time.time() + 120
        while True:
            try:
                with urllib.request.urlopen(f"{api}/health", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            assert server.poll() is None, (tmp / "server.log").read_text()[-3000:]
            assert time.time() < deadline, "the Prefect server did not start in 120 s"
            time.sleep(0.5)
        src, out = tmp / "data" / "source", tmp / "data" / "out"
        src.mkdir(parents=True)
        env = _clean_env(tmp / "client-home", PREFECT_API_URL=api)
        r = _run([bindir / "tetrapipe", "deploy", "--pool", "p", "--source", src, "--out", out,
                  "--json"], tmp / "outside", env)
        assert r.returncode == 0, r.stderr[-4000:]
        doc = json.loads(r.stdout)
        assert doc["skipped"] == {}, doc["skipped"]
        assert set(doc["deployments"]) == {f"{f}/tetrapipe" for f in installed["flows"]}, doc
        assert len(installed["flows"]) >= 4
    finally:
        os.killpg(server.pid, 15)
        try:
            server.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, 9)
            server.wait()
        log.close()
