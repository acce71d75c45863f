"""The package's import graph (docs/architecture.md): stages depend only downwards, there is
no import cycle, and the synthetic studio is used only by the demo, evaluation's
truth-based metrics, the tests and the benchmarks.

Every import of a dhmlite module is read from the source with ``ast``, those inside
functions included, so a lazy import cannot hide an arrow.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "dhmlite"
#: Stages that must never import the synthetic studio.
NO_SYNTH = ("rig", "io", "pose", "register", "render", "curate", "model", "runtime", "view")


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, modules: set[str]) -> set[str]:
    """The dhmlite modules ``path`` imports anywhere in its body (``from p import m`` counts
    as the module ``p.m`` where that is one)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "dhmlite"}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] != "dhmlite":
                continue
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                out.add(sub if sub in modules else node.module)
    return out


def unit(module: str) -> str:
    """The node of the stage graph: ``dhmlite.<subpackage>`` or a top-level module."""
    return ".".join(module.split(".")[:2])


def graph() -> dict[str, set[str]]:
    files = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    modules = set(files)
    edges: dict[str, set[str]] = {}
    for mod, path in files.items():
        for dep in imported_modules(path, modules):
            assert dep in modules or unit(dep) in modules, f"{mod} imports {dep}, which does not exist"
            a, b = unit(mod), unit(dep)
            if a != b and a != "dhmlite" and b != "dhmlite":
                edges.setdefault(a, set()).add(b)
    return edges


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(edges.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state and (c := visit(m)):
                return c
        state[n] = 2
        stack.pop()
        return None

    for n in sorted(edges):
        if n not in state and (c := visit(n)):
            return c
    return None


def test_stage_graph_has_no_cycle():
    cycle = find_cycle(graph())
    assert cycle is None, "import cycle between stages: " + " -> ".join(cycle)


@pytest.mark.parametrize("stage", NO_SYNTH)
def test_stages_do_not_import_the_studio(stage):
    deps = graph().get(f"dhmlite.{stage}", set())
    assert "dhmlite.synth" not in deps, f"dhmlite.{stage} imports dhmlite.synth"


def test_the_checks_can_fail():
    """The cycle finder and the import reader see what they should (a check that cannot
    fail is no check)."""
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}}) is None
    edges = graph()
    assert "dhmlite.rig" in edges["dhmlite.model"]  # the decoder skins with the rig
    assert "dhmlite.synth" in edges["dhmlite.demo"]  # the demo runs the studio
    assert "dhmlite.model" in edges["dhmlite.evaluate"]


def test_moved_modules_still_resolve_with_a_warning():
    """The dhmlite 0.1 paths that the README documented stay importable for one release."""
    import importlib

    from dhmlite._lazy import MOVED_MODULES

    for old, new in MOVED_MODULES.items():
        module = importlib.import_module(old)
        name = next(n for n in vars(importlib.import_module(new)) if not n.startswith("_"))
        with pytest.warns(DeprecationWarning, match=new):
            value = getattr(module, name)
        assert value is getattr(importlib.import_module(new), name)
    import dhmlite.model

    with pytest.warns(DeprecationWarning, match="dhmlite.pose.solver"):
        from dhmlite.model import keypoints_to_pose
    from dhmlite.pose import keypoints_to_pose as new

    assert keypoints_to_pose is new
    with pytest.raises(AttributeError):
        dhmlite.model.no_such_name  # noqa: B018


def test_help_imports_no_heavy_library():
    """`dhmlite --help` builds every command's parser without importing torch, Open3D, viser or
    trimesh (what made it take seconds); the command's stage loads when it runs."""
    import subprocess
    import sys

    code = ("import sys; from dhmlite.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('torch', 'open3d', 'trimesh', 'kornia', 'pymeshlab', 'viser') if m in sys.modules))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", f"building the parsers imported {out.strip()}"
