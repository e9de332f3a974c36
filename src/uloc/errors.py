"""The project's own error type.

Every problem a user can cause (bad input file, wrong option, missing data) is raised as a
:class:`ULocError` with a one-line message that names the file or option and the problem. The
CLI prints that line and exits non-zero; a traceback is shown only with ``ULOC_DEBUG=1``.
"""

from __future__ import annotations

import json
from pathlib import Path


class ULocError(Exception):
    """A user-facing error: its message is one line naming the file/option and the problem."""


class OptionError(ULocError, ValueError):
    """An option outside its range, found by a library's own checks (so also a ValueError)."""


class DataFormatError(ULocError, ValueError):
    """A data file that cannot be read as the expected layout."""

    def __init__(self, path, problem: str, line: int | None = None):
        where = f"{path}" if line is None else f"{path}, line {line}"
        super().__init__(f"{where}: {problem}")
        self.path = path
        self.line = line
        self.problem = problem


def read_json(path, what: str, missing: str):
    """The JSON value in ``path``, or a :class:`ULocError` naming the file: ``<path>: <missing>``
    where there is no such file, ``<path>: not a <what> (<the parser's error>)`` where it does
    not read or parse."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ULocError(f"{path}: {missing}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ULocError(f"{path}: not a {what} ({type(exc).__name__}: {str(exc).splitlines()[0]})") from None
