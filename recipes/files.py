"""Reading the files people write and validating YAML against a model, every problem as ``file:line: path: msg``.

The part of :mod:`recipes.loader` a command that reads one YAML file needs (``cell detect --materials``,
``cell sim-frame``'s scene), without the whole schema of recipes and cell profiles; :mod:`recipes.loader`
re-exports it. The limits on what a file may be are described there.
"""

from __future__ import annotations

import difflib
import os
import stat
from pathlib import Path
from typing import TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from recipes.errors import Problem, RecipeError
from recipes.material_schema import MaterialsBlock
from recipes.yaml_lines import Refused, line_of, load_yaml_with_lines
from vision.frame import file_kind
from vision.materials import Material

M = TypeVar("M", bound=BaseModel)

#: The largest data file (a toolpath or a path CSV, a calibration file) the cell reads for a recipe, bytes.
MAX_FILE_BYTES = 50 * 2**20
#: The largest YAML file (recipe, cell profile, materials, scene), bytes.
MAX_YAML_BYTES = 2**20
#: At most this many printable characters of a bad CSV line are quoted in a message.
QUOTE_CHARS = 40
#: At most this many problems are listed in one error (then how many more there are).
MAX_PROBLEMS = 50


class FileRefused(OSError):
    """A file the cell will not read: not a regular file, too large, binary, or outside the allowed folders.

    An ``OSError`` (the file cannot be read), whose ``str`` is the reason, without the file's content.
    """


def read_text_file(path: str | Path, limit: int = MAX_FILE_BYTES) -> str:
    """The text of a regular file of at most ``limit`` bytes, UTF-8 without NUL bytes.

    Raises ``FileNotFoundError`` (and the other ``OSError`` of opening it), :class:`FileRefused` for a special
    file (checked on the opened descriptor, so a FIFO is never waited on), a file over ``limit`` or a binary
    one, and ``UnicodeDecodeError`` for text that is not UTF-8.
    """
    if "\0" in str(path):
        raise FileRefused("a path with a NUL character")
    mode = os.stat(path)  # a socket or a device is refused before it is opened, a FIFO never waited on
    if not stat.S_ISREG(mode.st_mode):
        raise FileRefused(f"not a regular file ({file_kind(mode.st_mode)})")
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    with os.fdopen(fd, "rb") as fh:
        mode = os.fstat(fh.fileno())
        if not stat.S_ISREG(mode.st_mode):
            raise FileRefused(f"not a regular file ({file_kind(mode.st_mode)})")
        if mode.st_size > limit:
            raise FileRefused(f"{mode.st_size} bytes, more than the {limit} a file may have")
        data = fh.read(limit + 1)
    if len(data) > limit:
        raise FileRefused(f"more than the {limit} bytes a file may have")
    if b"\0" in data:
        raise FileRefused("a binary file, not text")
    return data.decode("utf-8")


def describe_read_error(exc: BaseException) -> str:
    """Why a file cannot be read, in a few words, without its content."""
    if isinstance(exc, FileNotFoundError):
        return "no such file"
    if isinstance(exc, FileRefused):
        return f"refused: {exc}"
    if isinstance(exc, UnicodeDecodeError):
        return f"not UTF-8 text (byte {exc.start})"
    if isinstance(exc, IsADirectoryError):
        return "refused: not a regular file (a directory)"
    if isinstance(exc, OSError):
        return f"cannot read ({exc.strerror or type(exc).__name__})"
    return f"cannot read ({type(exc).__name__})"


def quote_text(text: str, n: int = QUOTE_CHARS) -> str:
    """At most ``n`` printable characters of ``text``, quoted."""
    text = "".join(c if c.isprintable() else "?" for c in text)
    return repr(text if len(text) <= n else text[: n - 3] + "...")


def raise_problems(problems: list[Problem]) -> None:
    """Raise :class:`RecipeError` with ``problems`` (at most :data:`MAX_PROBLEMS`, each message cut to a
    reasonable length), if there are any."""
    if not problems:
        return
    shown = [
        p if len(p.message) <= 300 else Problem(p.file, p.line, p.path, p.message[:297] + "...", p.column)
        for p in problems[:MAX_PROBLEMS]
    ]
    if len(problems) > MAX_PROBLEMS:
        shown.append(Problem(problems[0].file, None, "", f"and {len(problems) - MAX_PROBLEMS} more problems"))
    raise RecipeError(shown)


def dotted(loc: tuple[object, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def _data_path(data: object, loc: tuple, kind: str = "") -> tuple:
    """The error location as a path in the data: without the tags pydantic adds for unions.

    A last part that is not in the data is kept for a missing or an extra key (that key is the point).
    """
    out: list = []
    node = data
    for i, part in enumerate(loc):
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, list) and isinstance(part, int) and 0 <= part < len(node):
            node = node[part]
        elif i < len(loc) - 1 or kind not in ("missing", "extra_forbidden"):
            continue  # a union tag ('pick_place') or a model name: not in the file
        out.append(part)
    return tuple(out)


def load_model(path: str | Path, model: type[M]) -> M:
    """Read ``path`` and validate it as ``model``; raise :class:`RecipeError` listing every problem."""
    return load_with_lines(path, model)[0]


def read_yaml(path: str | Path) -> tuple[object, dict]:
    """A YAML file's data and lines (:func:`recipes.yaml_lines.load_yaml_with_lines`), read as
    :func:`read_text_file` reads (at most :data:`MAX_YAML_BYTES`); raises :class:`RecipeError` naming the file
    (and the line and column of a YAML problem), never quoting it."""
    name = str(path)
    try:
        text = read_text_file(path, MAX_YAML_BYTES)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise RecipeError([Problem(name, None, "", describe_read_error(exc))]) from None
    try:
        return load_yaml_with_lines(text, name)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        column = mark.column + 1 if mark is not None else None
        msg = getattr(exc, "problem", None)
        if isinstance(exc, yaml.reader.ReaderError):
            msg = f"a character YAML does not allow (#x{exc.character:x})" if isinstance(exc.character, int) else None
        msg = "".join(c if c.isprintable() else "?" for c in str(msg))[:200] if msg else "malformed"
        what = "YAML refused" if isinstance(exc, Refused) else "not valid YAML"
        raise RecipeError([Problem(name, line, "", f"{what}: {msg}", column)]) from None


def load_with_lines(path: str | Path, model: type[M]) -> tuple[M, dict]:
    path = Path(path)
    name = str(path)
    data, lines = read_yaml(path)
    if not isinstance(data, dict):
        raise RecipeError([Problem(name, 1, "", f"expected a mapping at the top level, got {type(data).__name__}")])
    try:
        return model.model_validate(data), lines
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            loc = _data_path(data, tuple(err["loc"]), err["type"])
            msg = err["msg"].removeprefix("Value error, ")
            if err["type"] == "union_tag_invalid" and "_task_tag()" in msg:
                tag = err["ctx"]["tag"]
                msg = (
                    "an inspect task needs inspect: fibre or tape"
                    if tag.startswith("inspect/")
                    else f"unknown task kind {tag!r}: a task's kind is pick_place, print, or inspect "
                    "with inspect: fibre or tape"
                )
            if err["type"] == "extra_forbidden":
                msg = _unknown_key(data, loc, model)
            problems.append(Problem(name, line_of(lines, loc), dotted(loc), msg))
        raise_problems(problems)
        raise RecipeError([Problem(name, None, "", "invalid")]) from None  # pragma: no cover - errors() is never empty


def _schema_models() -> list[type[BaseModel]]:
    """Every model of the schema (recipes, profiles, materials and their parts)."""
    from recipes import schema

    return [m for m in vars(schema).values() if isinstance(m, type) and issubclass(m, BaseModel) and m is not BaseModel]


def _unknown_key(data: object, loc: tuple, model: type[BaseModel]) -> str:
    """The message for an unknown key at ``loc``: which key, and the nearest field of the models the mapping it
    is in can be (those that have every other key of that mapping), as a "did you mean"."""
    key = loc[-1] if loc else "?"
    node = data
    for part in loc[:-1]:
        try:
            node = node[part]
        except (KeyError, IndexError, TypeError):
            node = None
            break
    present = set(node) if isinstance(node, dict) else set()
    models = [set(m.model_fields) for m in _schema_models()]
    rest = present - {key}
    if len(loc) == 1:  # a top-level key: the file's own model
        fields = set(model.model_fields)
    else:
        fields = set().union(*(names for names in models if rest and rest <= names))
    if not fields:  # several unknown keys in one mapping: the models that have any of the others
        fields = set().union(*(names for names in models if rest & names))
    fields -= present
    text = f"unknown key {quote_text(str(key), 60)}"
    close = difflib.get_close_matches(str(key), sorted(fields), n=1, cutoff=0.6) if isinstance(key, str) else []
    if close:
        return f"{text}: did you mean {close[0]!r}?"
    return f"{text} (allowed here: {', '.join(sorted(fields))})" if 0 < len(fields) <= 24 else text


def load_materials(path: str | Path) -> list[Material]:
    """The material dictionary from the ``materials:`` block of a YAML file (a recipe, a scene, ...)."""
    return load_model(path, MaterialsBlock).to_materials()
