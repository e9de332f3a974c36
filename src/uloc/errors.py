"""The project's own error type.

Every problem a user can cause (bad input file, wrong option, missing data) is raised as a
:class:`ULocError` with a one-line message that names the file or option and the problem. The
CLI prints that line and exits non-zero; a traceback is shown only with ``ULOC_DEBUG=1``.
"""


class ULocError(Exception):
    """A user-facing error: its message is one line naming the file/option and the problem."""


class DataFormatError(ULocError, ValueError):
    """A data file that cannot be read as the expected layout."""

    def __init__(self, path, problem: str, line: int | None = None):
        where = f"{path}" if line is None else f"{path}, line {line}"
        super().__init__(f"{where}: {problem}")
        self.path = path
        self.line = line
        self.problem = problem
