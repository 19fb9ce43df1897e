"""The one error type for bad input: it names the file, the line (and column) and the field."""
from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad input a user can fix. The CLI turns it into exit code 2.

    ``str(err)`` reads ``file:line:column: field: message`` (parts that are unknown are left out,
    so ``file:line: field: message`` where the column is not known), the shape compilers use, so
    editors can jump to the spot. Lines and columns count from 1.
    """

    def __init__(self, path: str | Path | None, message: str, line: int | None = None,
                 field: str | None = None, column: int | None = None) -> None:
        self.path = None if path is None else str(path)
        self.line = line
        self.column = column if line is not None else None   # a column means nothing without its line
        self.field = field
        self.message = message
        super().__init__(str(self))

    def __str__(self) -> str:
        where = self.path or "<input>"
        if self.line is not None:
            where += f":{self.line}"
            if self.column is not None:
                where += f":{self.column}"
        head = f"{where}: {self.field}: " if self.field else f"{where}: "
        return head + self.message
