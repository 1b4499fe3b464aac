"""Credentials in URLs: found, refused in configs, and redacted in anything written.

A key belongs in an environment variable named by ``api_key_env``; a ``base_url``
like ``http://user:KEY@host/v1`` or ``https://host/v1?key=KEY`` would carry it into
``label/manifest.json``, the console and the logs. ``url_credential`` says what a URL
holds (the config refuses it, naming the part but never its value), and
``redact_urls`` replaces the secret parts of every URL in a text with ``***`` (the
CLI's error lines and its traceback log).
"""

from __future__ import annotations

import re
from urllib.parse import parse_qsl, urlsplit

KEY_PARAMS = frozenset(
    {"key", "api_key", "apikey", "api-key", "access_token", "token", "auth", "secret",
     "password", "sig", "signature", "x-api-key", "client_secret"}
)  # fmt: skip
"""Query parameters (lower-cased) whose value is a credential."""

_URL = re.compile(r"[a-zA-Z][a-zA-Z0-9+.-]*://[^\s'\"<>]+")
_USERINFO = re.compile(r"^([a-zA-Z][a-zA-Z0-9+.-]*://)[^/?#@]*@")
_PARAM = re.compile(r"([?&;])([^=&;#]+)=([^&;#]*)")


def url_credential(url: str) -> str | None:
    """What credential ``url`` holds (``"user info"``, ``"query parameter 'key'"``), or None."""
    if not url:
        return None
    try:
        parts = urlsplit(url)
    except ValueError:
        return None
    if parts.username is not None or parts.password is not None or "@" in parts.netloc:
        return "user info (user:password@)"
    for name, _ in parse_qsl(parts.query, keep_blank_values=True):
        if name.lower() in KEY_PARAMS:
            return f"query parameter {name!r}"
    return None


def redact_urls(text: str) -> str:
    """``text`` with the user info and key-like query values of every URL as ``***``."""

    def one(m: re.Match) -> str:
        url = _USERINFO.sub(r"\1***@", m.group(0))
        return _PARAM.sub(
            lambda p: (
                f"{p.group(1)}{p.group(2)}=***" if p.group(2).lower() in KEY_PARAMS else p.group(0)
            ),
            url,
        )

    return _URL.sub(one, text)
