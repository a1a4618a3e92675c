"""Every skip in the suite says why, and one that waits for an extra names it: a base install skips, never fails.

The rules are read from the test files' syntax trees, and the extras from the installed package's metadata
(pyproject.toml's optional dependencies), so a new extra or a new skip is checked without editing this file.
"""

from __future__ import annotations

import ast
import re
from importlib.metadata import requires
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
# The import name where it differs from the distribution's.
IMPORT_NAMES = {"opencv-python-headless": "cv2"}


def providers() -> tuple[set[str], dict[str, set[str]]]:
    """The base install's modules, and for each module of an extra the extras that list it themselves."""
    base, extras = set(), {}
    for line in requires("deepvo") or []:
        requirement, _, marker = line.partition(";")
        name = re.match(r"[A-Za-z0-9_.\-]+", requirement.strip()).group(0).lower()
        if name == "deepvo":
            continue  # an extra made of other extras (dev = train, export, ...) lists their modules there
        module = IMPORT_NAMES.get(name, name.replace("-", "_"))
        extra = re.search(r"""extra\s*==\s*["']([^"']+)["']""", marker)
        if extra:
            extras.setdefault(module, set()).add(extra.group(1))
        else:
            base.add(module)
    return base, extras


def text(node: ast.expr | None, constants: dict[str, str] | None = None) -> str | None:
    """A string literal's text, an f-string's literal parts or a module constant's; None for anything else."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    if isinstance(node, ast.JoinedStr):
        return "".join(v.value for v in node.values if isinstance(v, ast.Constant))
    if isinstance(node, ast.Name) and constants and node.id in constants:
        return constants[node.id]
    return None


def module_constants(tree: ast.Module) -> dict[str, str]:
    """``NAME = "text"`` at a module's top level, by name."""
    return {
        node.targets[0].id: node.value.value
        for node in tree.body
        if isinstance(node, ast.Assign)
        and len(node.targets) == 1
        and isinstance(node.targets[0], ast.Name)
        and isinstance(node.value, ast.Constant)
        and isinstance(node.value.value, str)
    }


def pytest_name(node: ast.expr) -> str | None:
    """``skip``, ``importorskip``, ``mark.skipif`` ... for a name of pytest's, dotted; None for others."""
    parts, func = [], node
    while isinstance(func, ast.Attribute):
        parts.append(func.attr)
        func = func.value
    if isinstance(func, ast.Name) and func.id == "pytest":
        return ".".join(reversed(parts))
    return None


def reason_of(node: ast.Call, *, positional: int | None, constants: dict[str, str]) -> str | None:
    """The reason a call gives: its text if known, "?" if computed (a message variable), else None."""
    given = next((k.value for k in node.keywords if k.arg in ("reason", "msg")), None)
    if given is None and positional is not None and len(node.args) > positional:
        given = node.args[positional]
    if given is None:
        return None
    literal = text(given, constants)
    return "?" if literal is None and not isinstance(given, ast.Constant) else literal


def above_the_checkout(node: ast.expr) -> bool:
    """``X.parent`` or ``X.parents[n]``: a path that leaves the folder it starts from."""
    if isinstance(node, ast.Subscript):
        node = node.value
    return isinstance(node, ast.Attribute) and node.attr in ("parent", "parents")


def problems(source: str, name: str) -> list[str]:
    """What is wrong with the skips in one test file's source (``name`` labels the messages).

    tests/conftest.py alone may name ../shared/data: its fixture skips without it, or fails in CI.
    """
    base, extras = providers()
    found = []
    tree = ast.parse(source)
    constants = module_constants(tree)
    called = {id(node.func) for node in ast.walk(tree) if isinstance(node, ast.Call)}
    for node in ast.walk(tree):
        where = f"{name}:{getattr(node, 'lineno', 0)}"
        if isinstance(node, ast.Attribute) and id(node) not in called:
            if pytest_name(node) in ("mark.skip", "mark.xfail"):
                found.append(f"{where}: a bare pytest.{pytest_name(node)} gives no reason")
            continue
        if (
            isinstance(node, ast.BinOp)
            and isinstance(node.op, ast.Div)
            and text(node.right) == "shared"
            and above_the_checkout(node.left)
        ):
            if name == "conftest.py":
                continue
            found.append(
                f"{where}: builds ../shared/data itself: use the shared_data fixture (CI fails without it)"
            )
            continue
        if not isinstance(node, ast.Call):
            continue
        call = pytest_name(node.func)
        if call == "importorskip":
            module = text(node.args[0]) if node.args else None
            top = (module or "").split(".")[0]
            reason = reason_of(node, positional=2, constants=constants)
            if top in base:
                found.append(
                    f"{where}: {module} is a base dependency: import it, a skip would hide its absence"
                )
            elif not reason:
                found.append(f"{where}: importorskip({module!r}) gives no reason")
            elif top in extras and reason != "?" and not any(f"deepvo[{e}]" in reason for e in extras[top]):
                wanted = " or ".join(f"deepvo[{extra}]" for extra in sorted(extras[top]))
                found.append(f"{where}: the reason for {module} should name its extra, {wanted}: {reason!r}")
        elif call in ("skip", "xfail", "mark.skip", "mark.xfail"):
            if not reason_of(node, positional=0, constants=constants):
                found.append(f"{where}: pytest.{call} gives no reason")
        elif call == "mark.skipif":
            if not reason_of(node, positional=None, constants=constants):
                found.append(f"{where}: pytest.mark.skipif gives no reason=")
    return found


def test_every_skip_in_the_suite_says_why_and_names_the_extra_it_needs():
    found = []
    for path in sorted(TESTS.rglob("*.py")):
        found += problems(path.read_text(), str(path.relative_to(TESTS)))
    assert not found, "\n".join(found)


@pytest.mark.parametrize(
    ("source", "fragment"),
    [
        ("pytest.importorskip('matplotlib')", "gives no reason"),
        ("pytest.importorskip('matplotlib.image', reason='needs matplotlib')", "deepvo[plot]"),
        ("pytest.importorskip('torch', reason='needs the plot extra: deepvo[plot]')", "deepvo[train]"),
        ("pytest.importorskip('cv2', reason='needs deepvo')", "is a base dependency"),
        ("pytest.importorskip('onnxruntime', reason='x')", "is a base dependency"),
        ("pytest.skip()", "pytest.skip gives no reason"),
        ("pytest.skip(allow_module_level=True)", "pytest.skip gives no reason"),
        ("@pytest.mark.skipif(True)\ndef test_x(): pass", "skipif gives no reason="),
        ("@pytest.mark.skip\ndef test_x(): pass", "a bare pytest.mark.skip gives no reason"),
        ("pytestmark = pytest.mark.xfail", "a bare pytest.mark.xfail gives no reason"),
        ("DATA = Path(__file__).parents[2].parent / 'shared' / 'data'", "use the shared_data fixture"),
        ("DATA = REPO.parent / 'shared'", "use the shared_data fixture"),
        ("@pytest.mark.skip()\ndef test_x(): pass", "pytest.mark.skip gives no reason"),
        ("pytest.xfail()", "pytest.xfail gives no reason"),
        ("MAP = 'needs folium'\npytest.importorskip('folium', reason=MAP)", "deepvo[map]"),
    ],
)
def test_a_skip_without_its_reason_is_found(source, fragment):
    found = problems(source, "case.py")
    assert len(found) == 1 and fragment in found[0], found


@pytest.mark.parametrize(
    "source",
    [
        "pytest.importorskip('matplotlib', reason=\"needs the plot extra: pip install 'deepvo[plot]'\")",
        "pytest.importorskip('torch', reason=f\"{what} needs the train extra: pip install 'deepvo[train]'\")",
        "pytest.importorskip('evo.core.metrics', reason=\"needs evo, in the dev extra: 'deepvo[dev]'\")",
        "pytest.importorskip('setuptools', minversion='77', reason='building the wheel needs setuptools>=77')",
        "pytest.skip('no ffmpeg', allow_module_level=True)",
        "pytest.mark.skipif(not ok, reason='needs ok')",
        "pytest.skip(message)",
        "PLOT = \"needs the plot extra: pip install 'deepvo[plot]'\"\npytest.importorskip('matplotlib', reason=PLOT)",
        "prefix = tmp_path / 'shared'",
    ],
)
def test_a_skip_with_its_reason_passes(source):
    assert problems(source, "case.py") == []


def test_every_extra_of_a_module_is_known_from_the_package_metadata():
    base, extras = providers()
    assert {"numpy", "cv2", "onnxruntime"} <= base
    assert extras["torch"] == {"train"} and extras["onnx"] == {"export"} and extras["matplotlib"] == {"plot"}
    assert extras["folium"] == {"map"} and extras["distributed"] == {"batch"} and extras["evo"] == {"dev"}
