"""The two kinds of failure: a user's mistake, and one bad item among many."""


class UserError(Exception):
    """Misuse (bad option, missing workspace or model): the CLI prints one line and exits 2."""


class ItemError(Exception):
    """One item (object, view, part) cannot be processed; it is recorded and the run goes on.

    The message is the reason a person reads in `physlabel status`; keep it one line.
    """
