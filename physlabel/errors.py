"""The kinds of failure: a user's mistake, one bad item among many, and a workspace that
cannot take writes."""

import errno as _errno


class UserError(Exception):
    """Misuse (bad option, missing workspace or model): the CLI prints one line and exits 2."""


class ItemError(Exception):
    """One item (object, view, part) cannot be processed; it is recorded and the run goes on.

    The message is the reason a person reads in `physlabel status`; keep it one line.
    """


class WorkspaceError(UserError):
    """The workspace itself cannot be written (disk full, read-only, quota): the run stops at
    once, with finished work intact, instead of failing every remaining item."""


# errno values that mean "the destination cannot take writes", not "this item is bad"
STORAGE_ERRNOS = {_errno.ENOSPC, _errno.EROFS, _errno.EDQUOT}


def storage_error(exc: BaseException) -> "WorkspaceError | None":
    if isinstance(exc, OSError) and exc.errno in STORAGE_ERRNOS:
        where = f" ({exc.filename})" if exc.filename else ""
        return WorkspaceError(f"cannot write the workspace: {exc.strerror}{where}; finished objects are kept, "
                              "free space or fix permissions and rerun to resume")
    return None


class TransientError(ItemError):
    """An item failed because something outside it failed (server refused or timed out,
    HTTP 5xx/429 after the retries): recorded as failed, retried by the next run, and the
    command exits non-zero."""


class ServiceUnavailable(UserError):
    """The model server cannot be used at all (not answering, not serving the model): the
    stage stops with one line instead of failing every remaining item."""
