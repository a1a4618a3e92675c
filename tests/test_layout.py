"""The layout is what the README says: which rooms exist, what each holds, and which way imports point.

Read from the source with ast, not by importing it, so that every import counts: those inside
functions and the lazy ones too.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# The checkout's folders and the packages they are installed as (pyproject.toml's package-dir).
PACKAGES = {
    "deepvo": "deepvo",
    "runtime": "deepvo.runtime",
    "training": "deepvo.training",
    "export": "deepvo.export",
}
# The runtime's rooms bottom to top; a room imports only rooms in tiers below its own.
TIERS = (
    ("errors",),
    ("files",),
    ("poses",),
    ("camera",),
    ("model",),
    ("sources",),
    ("motion",),
    ("evaluation",),
    ("outputs",),
    ("stream",),
    ("synth", "batch"),
    ("cli",),
)
TIER = {room: level for level, rooms in enumerate(TIERS) for room in rooms}
# What the base install does not have: the runtime may import none of it.
TORCH_SIDE = {"torch", "torchvision", "onnx", "onnxscript"}


def module_name(path: Path) -> tuple[str, bool]:
    """``runtime/motion/road.py`` -> ("deepvo.runtime.motion.road", False); a package's __init__ -> True."""
    folder, *rest = path.relative_to(REPO).with_suffix("").parts
    is_package = rest[-1] == "__init__"
    if is_package:
        rest = rest[:-1]
    return ".".join([PACKAGES[folder], *rest]), is_package


def imported_modules(path: Path) -> set[str]:
    """Every module ``path`` imports, absolute: ``from .x import y`` gives both ``pkg.x`` and ``pkg.x.y``."""
    name, is_package = module_name(path)
    here = name.split(".") if is_package else name.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(here[: len(here) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", None)) in ("import_module", "__import__")
            and node.args
            and isinstance(node.args[0], ast.Constant)
        ):
            found.add(node.args[0].value)
    return found


def sources(folder: str) -> list[Path]:
    return sorted((REPO / folder).rglob("*.py"))


def room_of(module: str) -> str | None:
    """The runtime room a ``deepvo.runtime...`` module belongs to, None for anything else."""
    parts = module.split(".")
    return parts[2] if parts[:2] == ["deepvo", "runtime"] and len(parts) > 2 else None


def rooms_on_disk() -> set[str]:
    """The runtime's rooms: its sub-packages and its top-level modules."""
    runtime = REPO / "runtime"
    packages = {p.parent.name for p in runtime.glob("*/__init__.py")}
    modules = {p.stem for p in runtime.glob("*.py") if p.name != "__init__.py"}
    return packages | modules


def first_docstring_line(path: Path) -> str:
    docstring = ast.get_docstring(ast.parse(path.read_text()))
    assert docstring, f"{path.relative_to(REPO)} has no docstring saying what lives there"
    return docstring.splitlines()[0].strip()


def test_every_room_has_a_place_in_the_order():
    assert rooms_on_disk() == set(TIER), "a room was added or removed: give it its tier in TIERS"


def test_rooms_import_only_rooms_below_them():
    wrong = []
    for path in sources("runtime"):
        room = room_of(module_name(path)[0])
        if room is None:  # runtime/__init__.py
            continue
        for module in imported_modules(path):
            target = room_of(module)
            if target is not None and target != room and TIER[target] >= TIER[room]:
                wrong.append(f"{path.relative_to(REPO)} ({room}) imports {module} ({target})")
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize(
    ("folder", "forbidden"),
    [
        ("runtime", {"deepvo.training", "deepvo.export", *TORCH_SIDE}),
        ("training", {"deepvo.export"}),
        ("deepvo", {"deepvo.training", "deepvo.export", *TORCH_SIDE}),
    ],
)
def test_imports_point_one_way(folder, forbidden):
    # export -> training -> runtime: export imports training's model to trace it, and the runtime
    # (and the public API in deepvo/) imports neither, nor torch.
    wrong = [
        f"{path.relative_to(REPO)} imports {module}"
        for path in sources(folder)
        for module in imported_modules(path)
        if module in forbidden or any(module.startswith(f"{name}.") for name in forbidden)
    ]
    assert not wrong, "\n".join(wrong)


def test_the_export_really_imports_training_and_the_runtime():
    # The rule above holds for the right reason: these folders' imports are read at all.
    imported = {module for path in sources("export") for module in imported_modules(path)}
    assert any(m.startswith("deepvo.training.") for m in imported)
    assert any(m.startswith("deepvo.runtime.") for m in imported)


def readme_layout_rows() -> list[tuple[str, str]]:
    readme = (REPO / "README.md").read_text()
    section = readme.split("\n## Layout\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"^\| `runtime/([a-z_]+)(?:/|\.py)` \| (.+?) \|$", section, re.M)


def test_the_readme_layout_names_every_room_bottom_to_top_with_its_docstring():
    runtime = REPO / "runtime"
    expected = []
    for rooms in TIERS:
        for room in rooms:
            path = runtime / room / "__init__.py" if (runtime / room).is_dir() else runtime / f"{room}.py"
            expected.append((room, first_docstring_line(path)))
    assert readme_layout_rows() == expected
