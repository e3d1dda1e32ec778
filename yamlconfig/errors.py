"""The errors a config file can give: ConfigError (one line naming the file, the line and the field)
and ConfigValueError (what a dataclass's `validate()` raises, located by the loader)."""
from __future__ import annotations

import re

__all__ = ["ConfigError", "ConfigValueError"]


def one_line(text: str) -> str:
    """`text` with its line breaks (and the spaces around them) made single spaces."""
    return re.sub(r"\s*\n\s*", " ", text).strip()


class ConfigError(Exception):
    """A config file is unusable; str() is one line: ``<file>:<line>: <field.path>: <problem>``.

    `line` is None when there is no line to point at (missing file); `field` is None for problems
    that belong to no field (syntax errors, empty file).
    """

    def __init__(self, file: str, line: int | None, field: str | None, problem: str) -> None:
        self.file = file
        self.line = line
        self.field = field
        self.problem = one_line(problem)
        super().__init__(file, line, field, self.problem)  # all four in args, so it pickles

    def __str__(self) -> str:
        parts = [self.file if self.line is None else f"{self.file}:{self.line}"]
        if self.field:
            parts.append(self.field)
        parts.append(self.problem)
        return ": ".join(parts)


class ConfigValueError(Exception):
    """Raised by a dataclass's `validate()`: `field` is a path relative to that instance."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.message = message
        super().__init__(field, message)

    def __str__(self) -> str:
        return f"{self.field}: {self.message}"
