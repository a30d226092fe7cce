"""The import rule: kernels and robots know no other project package; evaluation works on
arrays; factory uses kernels and robots; training reads stores only through factory."""

import ast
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
