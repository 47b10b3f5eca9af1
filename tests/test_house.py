"""The house rules of the package layout: the oracles are a room nothing in the renderer
imports, and no stage imports a later one."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "shearwarp_cl"


def imported_modules(path: Path) -> set:
    """Modules of the package that ``path`` imports, as dotted names under shearwarp_cl."""
    relative = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(relative.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    package = parts if path.name == "__init__.py" else parts[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            if node.level == 0 and not module.startswith("shearwarp_cl"):
                continue
            found.add(module)
            found.update(f"{module}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("shearwarp_cl"))
    return found


def imports_of(target: str) -> set:
    path = PACKAGE.parent / (target.replace(".", "/") + ".py")
    if not path.exists():
        path = PACKAGE.parent / target.replace(".", "/")
        return set().union(*(imported_modules(p) for p in path.rglob("*.py")))
    return imported_modules(path)


def test_importing_the_package_or_the_renderer_loads_no_oracle():
    code = ("import sys, shearwarp_cl, shearwarp_cl.render, shearwarp_cl.raycast, shearwarp_cl.cli; "
            "print([m for m in sys.modules if m.startswith('shearwarp_cl.golden')])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize("module, forbidden", [
    ("shearwarp_cl.golden", ("shearwarp_cl.warp", "shearwarp_cl.composite",
                             "shearwarp_cl.raycast.caster", "shearwarp_cl.render")),
    ("shearwarp_cl.raycast", ("shearwarp_cl.golden",)),
    ("shearwarp_cl.rle", ("shearwarp_cl.factor", "shearwarp_cl.composite", "shearwarp_cl.warp")),
    ("shearwarp_cl.classify", ("shearwarp_cl.rle", "shearwarp_cl.factor", "shearwarp_cl.render")),
    ("shearwarp_cl.volume", ("shearwarp_cl.classify", "shearwarp_cl.transfer",
                             "shearwarp_cl.shading", "shearwarp_cl.render")),
    ("shearwarp_cl.memory", ("shearwarp_cl.volume", "shearwarp_cl.classify", "shearwarp_cl.render")),
])
def test_no_room_imports_a_later_or_an_oracle_stage(module, forbidden):
    imports = imports_of(module)
    for name in forbidden:
        assert not any(i == name or i.startswith(name + ".") for i in imports), (module, name)
