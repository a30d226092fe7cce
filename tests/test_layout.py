"""The import rule: kernels and robots know no other project package; evaluation works on
arrays; factory uses kernels and robots; training reads stores only through factory."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"factory", "kernels", "robots", "training", "evaluation"}
ALLOWED = {
    "kernels": set(),
    "robots": set(),
    "evaluation": set(),
    "factory": {"kernels", "robots"},
    "training": {"factory", "evaluation"},
}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found & PACKAGES


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_imports_flow_one_way(package):
    folder = ROOT / package
    assert folder.is_dir(), f"{package}/ is missing"
    bad = {}
    for py in folder.rglob("*.py"):
        extra = _imports(py) - ALLOWED[package] - {package}
        if extra:
            bad[str(py.relative_to(ROOT))] = sorted(extra)
    assert not bad, f"forbidden imports: {bad}"


def test_kernels_import_no_torch():
    for py in (ROOT / "kernels").rglob("*.py"):
        tree = ast.parse(py.read_text())
        mods = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import)
                for a in n.names}
        mods |= {n.module.split(".")[0] for n in ast.walk(tree)
                 if isinstance(n, ast.ImportFrom) and n.module and n.level == 0}
        assert "torch" not in mods, py


def test_the_command_line_is_built_without_torch_scipy_or_matplotlib():
    """``factory --help`` and the dataset commands' parsing import none of training's heavy
    dependencies (the plugin's choices come from training.options), and the plugin's
    subcommands are still there."""
    code = ("import sys; from factory.cli import _build_parser; p = _build_parser(); "
            "sub = next(a for a in p._actions if a.dest == 'command'); "
            "print(sorted(sub.choices)); "
            "print(sorted(m for m in ('torch', 'scipy', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=ROOT).stdout.splitlines()
    assert {"build", "train", "evaluate", "study", "compare", "report"} <= set(ast.literal_eval(out[0]))
    assert out[1] == "[]"


MAX_POSITIONAL = 6      # parameters a call may pass by position (self and cls not counted)
MAX_LINES = 60          # lines of one function in training/ (the loop reads top to bottom)


def _functions(package: str):
    for py in sorted((ROOT / package).rglob("*.py")):
        for node in ast.walk(ast.parse(py.read_text(), filename=str(py))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield f"{py.relative_to(ROOT)}:{node.lineno} {node.name}", node


def _is_warp(node) -> bool:
    """Warp kernels and functions take their arrays by position, as Warp launches them."""
    return any(isinstance(d, ast.Attribute) and d.attr in ("kernel", "func")
               or isinstance(d, ast.Call) and isinstance(d.func, ast.Attribute)
               and d.func.attr in ("kernel", "func") for d in node.decorator_list)


def _positional(node) -> int:
    names = [a.arg for a in node.args.posonlyargs + node.args.args]
    return len(names) - (names[:1] in (["self"], ["cls"]))


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_no_long_positional_signatures(package):
    bad = [f"{where} takes {_positional(n)}" for where, n in _functions(package)
           if not _is_warp(n) and _positional(n) > MAX_POSITIONAL]
    assert not bad, f"more than {MAX_POSITIONAL} positional parameters (use keyword-only): {bad}"


def test_training_functions_fit_a_screen():
    bad = [f"{where} has {n.end_lineno - n.lineno + 1} lines" for where, n in _functions("training")
           if n.end_lineno - n.lineno + 1 > MAX_LINES]
    assert not bad, f"functions over {MAX_LINES} lines in training/: {bad}"
