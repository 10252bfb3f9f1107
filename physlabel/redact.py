"""Secrets out of what is printed or stored: a URL's user:password and an API key's value.

Error lines, server messages, the lock file and pipeline.json pass through `redact`; the
requests themselves still carry the real credentials (physlabel/vlm/http.py).
"""
from __future__ import annotations

import re
from typing import Iterable
from urllib.parse import urlsplit, urlunsplit

MASK = "***"
SHORT_SECRET = 8  # characters: a shorter secret is masked only where it stands alone
# scheme://user:password@ up to the host: the characters RFC 3986 allows in userinfo
# (unreserved, %-escapes, sub-delims, ':'), and a raw '@' in the password (greedy, up to the
# last '@' before anything else)
_URL_CREDENTIALS = re.compile(r"\b([A-Za-z][A-Za-z0-9+.-]*://)[\w.~%!$&'()*+,;=:@-]+@")


def redact(text: str, secrets: Iterable[str | None] = ()) -> str:
    """`text` fit to print or store: every URL's user:password masked (`http://***@host`)
    and every given secret (an API key's value) replaced by the mask. Whatever shows or
    stores a URL, a server's message or an error that may hold one passes through here."""
    text = _URL_CREDENTIALS.sub(rf"\1{MASK}@", text)
    for secret in sorted({s for s in secrets if s}, key=len, reverse=True):  # longest first: no partial leftovers
        if len(secret) < SHORT_SECRET:
            # a short key ("EMPTY", as vLLM setups use, or "1") stands alone wherever it is
            # the key; inside a word it is some other text, which stays readable
            text = re.sub(rf"(?<![A-Za-z0-9]){re.escape(secret)}(?![A-Za-z0-9])", MASK, text)
        else:
            text = text.replace(secret, MASK)
    return text


def redact_url(url: str) -> str:
    """A URL fit to show: its user:password as the URL parser reads it (whatever characters
    it holds) replaced by the mask."""
    parts = urlsplit(url)
    if "@" not in parts.netloc:
        return redact(url)
    return urlunsplit(parts._replace(netloc=f"{MASK}@{parts.netloc.rpartition('@')[2]}"))
