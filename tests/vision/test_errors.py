"""The exception trees drawn in the docstrings of ``vision.errors`` and ``drivers.errors`` are the real ones.

Every project module is imported (so every subclass of ``CellError`` exists), then the drawing's classes,
their parents and their modules are compared with ``__subclasses__()``, recursively.
"""

from __future__ import annotations

import importlib
import pkgutil
import re

import pytest

import drivers.errors
import vision.errors
from vision.errors import CellError

PACKAGES = ("vision", "recipes", "drivers", "states", "cell")
#: the other end of the wire: they import nothing of the project, and no error of it
SKIP = ("drivers.emulators",)
#: third-party SDKs a module may need; a module that cannot import for want of one is left out
OPTIONAL_SDKS = {"pyrealsense2", "rtde_control", "rtde_receive", "rtde_io", "serial", "transitions"}

_LINE = re.compile(r"^(?P<lead>[ │├└─]*)(?P<name>[A-Z]\w*)[^(]*(?:\([^)]*\)\s*)*?\((?P<module>[a-z_]\w*(?:\.\w+)+)\)")


def import_every_module() -> list[str]:
    """Import every module of the project's packages; the names of those left out (a missing SDK)."""
    left_out = []
    for pkg in PACKAGES:
        package = importlib.import_module(pkg)
        for info in pkgutil.walk_packages(package.__path__, f"{pkg}.", onerror=lambda name: None):
            if info.name.startswith(SKIP):
                continue
            try:
                importlib.import_module(info.name)
            except ModuleNotFoundError as exc:
                if (exc.name or "").split(".")[0] not in OPTIONAL_SDKS:
                    raise
                left_out.append(info.name)
    return left_out


def drawn_tree(doc: str) -> tuple[str, dict[str, tuple[str | None, str]]]:
    """The tree drawn in a docstring's ``::`` block: its root and ``{class: (parent, module)}``.

    A class's depth is the column of its name (four characters a level); lines without a class at a tree
    position (a wrapped description) are skipped.
    """
    block = doc.split("::\n", 1)[1]
    lines = block.splitlines()
    lines = lines[next(i for i, line in enumerate(lines) if line.strip()) :]
    base = len(lines[0]) - len(lines[0].lstrip())
    nodes: dict[str, tuple[str | None, str]] = {}
    stack: list[str] = []
    for line in lines:
        if not line.strip():
            break
        m = _LINE.match(line[base:])
        if m is None:
            continue
        lead = m["lead"]
        assert len(lead) % 4 == 0, f"misaligned: {line!r}"
        depth = len(lead) // 4
        assert depth <= len(stack), f"a level skipped: {line!r}"
        del stack[depth:]
        name = m["name"]
        assert name not in nodes, f"{name} is drawn twice"
        nodes[name] = (stack[-1] if stack else None, m["module"])
        stack.append(name)
    root = next(n for n, (parent, _) in nodes.items() if parent is None)
    return root, nodes


def real_tree(root: type) -> dict[str, tuple[str | None, str]]:
    """``{class: (parent, module)}`` of ``root`` and its project subclasses (test-made ones left out)."""
    out: dict[str, tuple[str | None, str]] = {root.__name__: (None, root.__module__)}

    def walk(cls: type) -> None:
        for sub in cls.__subclasses__():
            if sub.__module__.split(".")[0] not in PACKAGES:
                continue
            assert sub.__name__ not in out, f"two errors named {sub.__name__}: {sub.__module__}, {out[sub.__name__]}"
            out[sub.__name__] = (cls.__name__, sub.__module__)
            walk(sub)

    walk(root)
    return out


@pytest.fixture(scope="module")
def every_module_imported() -> list[str]:
    return import_every_module()


def _same_module(drawn: str, real: str) -> bool:
    # ``cell.cli`` may become a package: a class drawn in a module may live in one of its submodules
    return real == drawn or real.startswith(drawn + ".")


@pytest.mark.parametrize(("module", "root"), [(vision.errors, CellError), (drivers.errors, drivers.errors.DriverError)])
def test_the_drawn_tree_is_the_real_one(every_module_imported, module, root):
    drawn_root, drawn = drawn_tree(module.__doc__)
    real = real_tree(root)
    for name, (_, mod) in list(drawn.items()):  # a class of a module left out (its SDK is missing) is excused
        if name not in real and any(_same_module(mod, gone) for gone in every_module_imported):
            del drawn[name]
    assert drawn_root == root.__name__
    assert sorted(drawn) == sorted(real), (
        f"drawn in {module.__name__} but not a class: {sorted(set(drawn) - set(real))}; "
        f"a class not drawn: {sorted(set(real) - set(drawn))}"
    )
    for name, (parent, mod) in real.items():
        assert drawn[name][0] == parent, f"{name}: drawn under {drawn[name][0]}, derives from {parent}"
        assert _same_module(drawn[name][1], mod), f"{name}: drawn in {drawn[name][1]}, defined in {mod}"


def test_the_parser_reads_names_parents_and_modules():
    doc = """x::

        A           (a.b)   the root
        ├── B(k=)   (a.c)   one
        │   └── C   (a.c)   wrapped
        │               description
        └── D       (a.d.e) two
    """
    root, nodes = drawn_tree(doc)
    assert root == "A"
    assert nodes == {"A": (None, "a.b"), "B": ("A", "a.c"), "C": ("B", "a.c"), "D": ("A", "a.d.e")}
