"""A YAML loader that keeps line numbers and does not turn ``on``/``off``/``yes``/``no`` into booleans.

YAML 1.1 (PyYAML's default) reads ``on``, ``off``, ``yes``, ``no`` as booleans, so a material named
``no`` or a value ``off`` silently changes type. Here only ``true``/``false`` are booleans (as in
YAML 1.2), and every mapping key and sequence item remembers the line it came from, so a problem can
be reported as ``file:line: path: message``.

>>> data, lines = load_yaml_with_lines("a: on\\nb:\\n  - 1\\n  - true\\n")
>>> data
{'a': 'on', 'b': [1, True]}
>>> lines[("b", 1)]
4
"""

from __future__ import annotations

import re

import yaml

Path = tuple[object, ...]


class _Loader(yaml.SafeLoader):
    """SafeLoader whose booleans are only true/false."""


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


def load_yaml_with_lines(text: str, source: str = "<string>") -> tuple[object, dict[Path, int]]:
    """Parse YAML text; returns ``(data, lines)`` with ``lines[path]`` the 1-based line of each node.

    Raises ``yaml.YAMLError`` (with its own line) for text that is not YAML.
    """
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
    finally:
        loader.dispose()
    lines: dict[Path, int] = {}
    if node is None:
        return None, lines
    return _convert(loader, node, (), lines), lines


def _convert(loader: _Loader, node: yaml.Node, path: Path, lines: dict[Path, int]) -> object:
    lines[path] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        loader.flatten_mapping(node)
        out: dict[object, object] = {}
        for key_node, value_node in node.value:
            key = loader.construct_object(key_node, deep=True)
            if not isinstance(key, (str, int, float, bool)) and key is not None:
                raise yaml.constructor.ConstructorError(
                    None, None, "mapping keys must be plain values", key_node.start_mark
                )
            out[key] = _convert(loader, value_node, (*path, key), lines)
            lines[(*path, key)] = key_node.start_mark.line + 1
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
