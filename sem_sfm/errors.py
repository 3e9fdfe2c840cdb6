"""User-facing errors: the CLI prints them as one line and exits non-zero, no traceback."""


class SemSfmError(Exception):
    """An error caused by the user's input (bad path, bad file, refused overwrite).

    The message must name the file and the problem. ``exit_code`` is what the CLI returns.
    """

    exit_code = 2

    def __init__(self, message: str, exit_code: int | None = None):
        super().__init__(message)
        if exit_code is not None:
            self.exit_code = exit_code


class NothingReconstructed(SemSfmError):
    """The input was valid but no model could be built (exit code 3)."""

    exit_code = 3
