"""The one error family prep raises for bad data, bad settings and kernel failures.

Programmer mistakes stay asserts; everything a user can act on is a `PrepError` whose
`str()` is one line naming the file (when there is one) and the cause.

Exit codes, documented once (the CLI uses these):
    0  every part converted
    1  some parts failed (the others are still written)
    2  usage or configuration error (nothing converted)
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_PART_FAILED = 1
EXIT_USAGE = 2


class PrepError(Exception):
    """Bad input or a kernel failure; the message is one line a user can act on."""

    def __init__(self, message: str, path: str | None = None):
        message = " ".join(str(message).split())  # one line, always
        self.path = path
        self.reason = message
        super().__init__(f"{path}: {message}" if path else message)


class CadReadError(PrepError):
    """The file is empty, truncated, not CAD, or holds no usable shape."""


class TessellationError(PrepError):
    """Meshing failed or would exceed the part's budget."""


class ConfigError(PrepError):
    """A setting or config file is invalid (exit code 2)."""
