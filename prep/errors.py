"""The one error family prep raises for bad data, bad settings and kernel failures.

Programmer mistakes stay asserts; everything a user can act on is a `PrepError` whose
`str()` is one line naming the file (when there is one) and the cause.

Exit codes, documented once (the CLI uses these; `batch_exit_code` picks one for a run):
    0  every input converted, and every file the run writes was written
    1  some inputs failed or were skipped (the others are still written; report.json says
       why for each)
    2  usage or configuration error, nothing converted: a bad flag or config, an output
       directory that is a file, under a file, a dangling link or not writable, or one that
       another batch is writing into at the moment (OUT/.prep-lock)
    3  every input converted, but a file beside the outputs could not be written: a cache
       record (the next run converts that input again) or report.html; report.json's
       "write_errors" and stderr say which
  130  interrupted (Ctrl-C)
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_PART_FAILED = 1
EXIT_USAGE = 2
EXIT_WRITE_FAILED = 3
EXIT_INTERRUPTED = 130


class PrepError(Exception):
    """Bad input or a kernel failure; the message is one line a user can act on."""

    def __init__(self, message: str, path: str | None = None):
        message = " ".join(str(message).split())  # one line, always
        self.path = path
        self.reason = message
        super().__init__(f"{path}: {message}" if path else message)


class CadReadError(PrepError):
    """The file is empty, truncated, not CAD, or holds no usable shape."""


class PartialFileError(CadReadError):
    """The file lost entities on the way into OCCT (unreadable or unknown entities,
    references to entities that are not there, faces that did not transfer), and partial
    files are not allowed. `partial` holds the counts and the first messages, as the
    report's "partial" entry (`prep.kernel.read.TransferCheck.as_dict`)."""

    def __init__(self, message: str, path: str | None = None, partial: dict | None = None):
        super().__init__(message, path)
        self.partial = partial


class TessellationError(PrepError):
    """Meshing failed or would exceed the part's budget."""


class ConfigError(PrepError):
    """A setting or config file is invalid (exit code 2)."""


def batch_exit_code(report: dict) -> int:
    """The exit code of a finished batch from its report (report.json's content): failed
    or skipped inputs, or a merged scene that failed, first (1), then files beside the outputs that could not be written
    (3), else 0. Counted from the entries, so that an edited report's totals cannot hide
    a failed one."""
    if any(not isinstance(p, dict) or p.get("status") != "ok" for p in report.get("parts") or []):
        return EXIT_PART_FAILED
    merged = report.get("scene")
    if merged is not None and (not isinstance(merged, dict) or merged.get("status") != "ok"):
        return EXIT_PART_FAILED
    if report.get("write_errors"):
        return EXIT_WRITE_FAILED
    return EXIT_OK
