"""The packages' code keeps the shape issue 25 gave it: no function over 80 lines (docstring
included). mccabe complexity is ruff's C90 (pyproject: max-complexity 15), run by `make lint`."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "fitting", "diffusion", "flows", "toydata")
MAX_LINES = 80
#: "path:function" -> why it may be longer (generated or table code only); none today
ALLOWED: dict[str, str] = {}


def function_lengths(folder: Path, root: Path = ROOT) -> dict[str, int]:
    """{"pkg/module.py:Class.name": lines} of every function and method under `folder`
    (paths relative to `root`)."""
    out = {}
    for path in sorted(folder.rglob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        stack = [(tree, "")]
        while stack:
            node, prefix = stack.pop()
            for child in ast.iter_child_nodes(node):
                if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    name = f"{prefix}{child.name}"
                    if not isinstance(child, ast.ClassDef):
                        out[f"{path.relative_to(root)}:{name}"] = \
                            child.end_lineno - child.lineno + 1
                    stack.append((child, name + "."))
    return out


def test_no_function_over_80_lines():
    lengths = {k: v for pkg in PACKAGES for k, v in function_lengths(ROOT / pkg).items()}
    assert len(lengths) > 1000          # the walk saw the packages (and their methods)
    long = {k: v for k, v in lengths.items() if v > MAX_LINES and k not in ALLOWED}
    assert not long, f"functions over {MAX_LINES} lines (split them, or say why in ALLOWED): {long}"


def test_the_measure_counts_what_it_says(tmp_path):
    (tmp_path / "m.py").write_text("def f():\n" + "    x = 1\n" * 80 + "\n\nclass C:\n"
                                   "    def g(self):\n        '''doc'''\n        return 1\n")
    got = {k.split(":")[1]: v for k, v in function_lengths(tmp_path, tmp_path).items()}
    assert got == {"f": 81, "C.g": 3}

