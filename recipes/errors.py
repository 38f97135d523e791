"""The error of a bad recipe, cell profile or materials file: every problem at once, with its line."""

from __future__ import annotations

from dataclasses import dataclass

from vision.errors import CellError


@dataclass(frozen=True)
class Problem:
    """One problem: the file, the 1-based line (or None), the field path, what is wrong, and the 1-based
    column when it is known (``file:line:column:``)."""

    file: str
    line: int | None
    path: str
    message: str
    column: int | None = None

    def __str__(self) -> str:
        where = f"{self.file}:{self.line}" if self.line else self.file
        if self.line and self.column:
            where += f":{self.column}"
        return f"{where}: {self.path}: {self.message}" if self.path else f"{where}: {self.message}"


class RecipeError(CellError):
    """A recipe, cell profile or materials file is invalid.

    ``problems`` lists every problem found, each rendered as ``file:line: path.to.field: message``;
    ``str(exc)`` is those lines joined.
    """

    def __init__(self, problems: list[Problem]) -> None:
        self.problems = list(problems)
        super().__init__("\n".join(str(p) for p in self.problems) or "invalid recipe")
