"""A YAML loader that keeps line numbers, does not turn ``on``/``off``/``yes``/``no`` into booleans, and
refuses what would make a small file cost a lot.

YAML 1.1 (PyYAML's default) reads ``on``, ``off``, ``yes``, ``no`` as booleans, so a material named
``no`` or a value ``off`` silently changes type. Here only ``true``/``false`` are booleans (as in
YAML 1.2), and every mapping key and sequence item remembers the line (and column) it came from, so a
problem can be reported as ``file:line: path: message``.

Recipes are files people share, so the loader also refuses, while it parses (``yaml.YAMLError`` with the
line and column of the offending node, before anything large is built):

- more than :data:`MAX_ALIASES` alias uses (``*name``), a document that would expand (every alias
  counted as the whole node it stands for) to more than :data:`MAX_NODES` values (a "billion laughs"),
  and an alias inside the node it names (a recursive structure);
- nesting deeper than :data:`MAX_DEPTH` levels, counted through aliases too;
- integers outside the signed 64-bit range, and numbers that are not finite (``.inf``, ``.nan``, ``1e400``);
- a key given twice in one mapping (the second would silently win).

>>> data, lines = load_yaml_with_lines("a: on\\nb:\\n  - 1\\n  - true\\n")
>>> data
{'a': 'on', 'b': [1, True]}
>>> lines[("b", 1)]
4
>>> lines.columns[("b", 1)]
5
"""

from __future__ import annotations

import math
import re

import yaml
from yaml.constructor import ConstructorError

Path = tuple[object, ...]

#: Alias uses (``*name``) a document may hold.
MAX_ALIASES = 100
#: Values (scalars, sequences and mappings, each alias counted as the whole node it names) a document may
#: expand to: far above any recipe (the examples hold a few hundred), far below what costs memory.
MAX_NODES = 25_000
#: Levels of nesting (sequences and mappings in each other) a document may have.
MAX_DEPTH = 64
#: The range of integers (signed 64 bits).
INT_MIN, INT_MAX = -(2**63), 2**63 - 1


class Refused(yaml.MarkedYAMLError):
    """YAML this loader will not build: too many aliases, too large once expanded, too deep, a number out of
    range; ``problem_mark`` is where."""

    def __init__(self, problem: str, mark) -> None:
        super().__init__(None, None, problem, mark)


class Lines(dict):
    """``{path: 1-based line}`` of every node (a mapping key's path: the key's line), and in
    :attr:`columns` ``{path: 1-based column}`` of the same."""

    def __init__(self) -> None:
        super().__init__()
        self.columns: dict[Path, int] = {}


class _Loader(yaml.SafeLoader):
    """SafeLoader whose booleans are only true/false, and which refuses costly or ambiguous documents."""

    def __init__(self, stream) -> None:
        super().__init__(stream)
        self._aliases = 0
        self._depth = 0
        self._expanded = 0  # values of the document so far, aliases expanded
        self._cost: dict[int, tuple[int, int]] = {}  # id(node) -> (values, depth) of the node expanded

    def compose_node(self, parent, index):  # type: ignore[override]
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            self._aliases += 1
            if self._aliases > MAX_ALIASES:
                raise Refused(f"more than {MAX_ALIASES} aliases (*name)", event.start_mark)
            node = super().compose_node(parent, index)
            if id(node) not in self._cost:
                raise Refused(
                    f"alias *{event.anchor} is inside the node it names (a recursive structure)", event.start_mark
                )
            self._count(self._cost[id(node)][0], event.start_mark)
            return node
        mark = self.peek_event().start_mark
        self._depth += 1
        if self._depth > MAX_DEPTH:
            raise Refused(f"nested deeper than {MAX_DEPTH} levels", mark)
        try:
            node = super().compose_node(parent, index)
        finally:
            self._depth -= 1
        self._count(1, mark)
        if isinstance(node, yaml.MappingNode):
            children = [n for pair in node.value for n in pair]
        elif isinstance(node, yaml.SequenceNode):
            children = list(node.value)
        else:
            children = []
        costs = [self._cost[id(c)] for c in children]
        depth = 1 + max((c[1] for c in costs), default=0)
        if depth > MAX_DEPTH:
            raise Refused(f"nested deeper than {MAX_DEPTH} levels through aliases", mark)
        self._cost[id(node)] = (1 + sum(c[0] for c in costs), depth)
        return node

    def _count(self, n: int, mark) -> None:
        self._expanded += n
        if self._expanded > MAX_NODES:
            raise Refused(f"the document expands to more than {MAX_NODES} values (aliases included)", mark)

    def compose_mapping_node(self, anchor):  # type: ignore[override]
        node = super().compose_mapping_node(anchor)
        seen: dict[tuple[str, str], int] = {}
        for key, _value in node.value:
            if not isinstance(key, yaml.ScalarNode) or key.tag == "tag:yaml.org,2002:merge":
                continue
            ident = (key.tag, key.value)
            if ident in seen:
                raise ConstructorError(
                    None,
                    None,
                    f"key {_short(key.value)!r} is given twice (first on line {seen[ident]})",
                    key.start_mark,
                )
            seen[ident] = key.start_mark.line + 1
        return node

    def construct_yaml_int(self, node):  # type: ignore[override]
        text = str(node.value).replace("_", "")
        if len(text) > 80:
            raise Refused("an integer outside the 64-bit range", node.start_mark)
        value = super().construct_yaml_int(node)
        if not INT_MIN <= value <= INT_MAX:
            raise Refused("an integer outside the 64-bit range", node.start_mark)
        return value

    def construct_yaml_float(self, node):  # type: ignore[override]
        value = super().construct_yaml_float(node)
        if not math.isfinite(value):
            raise Refused("a number that is not finite (.inf, .nan, or out of range)", node.start_mark)
        return value


_Loader.yaml_implicit_resolvers = {
    first: [(tag, rx) for tag, rx in resolvers if tag != "tag:yaml.org,2002:bool"]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_BOOL = re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$")
for _first in "tTfF":
    _Loader.yaml_implicit_resolvers.setdefault(_first, []).insert(0, ("tag:yaml.org,2002:bool", _BOOL))


def _bool(loader: yaml.SafeLoader, node: yaml.Node) -> bool:
    return loader.construct_scalar(node).lower() == "true"  # type: ignore[union-attr]


_Loader.add_constructor("tag:yaml.org,2002:bool", _bool)
_Loader.add_constructor("tag:yaml.org,2002:int", _Loader.construct_yaml_int)
_Loader.add_constructor("tag:yaml.org,2002:float", _Loader.construct_yaml_float)


def _short(text: str, n: int = 40) -> str:
    """At most ``n`` printable characters of ``text`` (for messages)."""
    text = "".join(c if c.isprintable() else "?" for c in str(text))
    return text if len(text) <= n else text[: n - 3] + "..."


def load_yaml_with_lines(text: str, source: str = "<string>") -> tuple[object, Lines]:
    """Parse YAML text; returns ``(data, lines)`` with ``lines[path]`` the 1-based line of each node (and
    ``lines.columns[path]`` its column).

    Raises ``yaml.YAMLError`` (with its own line) for text that is not YAML or that the loader refuses
    (see the module docstring).
    """
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
    finally:
        loader.dispose()
    lines = Lines()
    if node is None:
        return None, lines
    return _convert(loader, node, (), lines), lines


def _convert(loader: _Loader, node: yaml.Node, path: Path, lines: Lines) -> object:
    lines[path] = node.start_mark.line + 1
    lines.columns[path] = node.start_mark.column + 1
    if isinstance(node, yaml.MappingNode):
        loader.flatten_mapping(node)
        out: dict[object, object] = {}
        for key_node, value_node in node.value:
            key = loader.construct_object(key_node, deep=True)
            if not isinstance(key, (str, int, float, bool)) and key is not None:
                raise ConstructorError(None, None, "mapping keys must be plain values", key_node.start_mark)
            out[key] = _convert(loader, value_node, (*path, key), lines)
            lines[(*path, key)] = key_node.start_mark.line + 1
            lines.columns[(*path, key)] = key_node.start_mark.column + 1
        return out
    if isinstance(node, yaml.SequenceNode):
        return [_convert(loader, item, (*path, i), lines) for i, item in enumerate(node.value)]
    return loader.construct_object(node, deep=True)


def line_of(lines: dict[Path, int], path: Path) -> int | None:
    """The line of ``path``, or of its nearest ancestor that has one."""
    p = tuple(path)
    while True:
        if p in lines:
            return lines[p]
        if not p:
            return None
        p = p[:-1]


def column_of(lines: dict[Path, int], path: Path) -> int | None:
    """The column of ``path`` (or of its nearest ancestor that has a line), when ``lines`` keeps columns."""
    columns = getattr(lines, "columns", {})
    p = tuple(path)
    while True:
        if p in lines:
            return columns.get(p)
        if not p:
            return None
        p = p[:-1]
