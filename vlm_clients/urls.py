"""Credentials in URLs: found, refused in configs, and redacted in anything written.

A key belongs in an environment variable named by ``api_key_env``; a ``base_url``
like ``http://user:KEY@host/v1``, ``https://host/v1?key=KEY``, ``https://host/v1#key=KEY``
or ``https://host/v1;key=KEY`` would carry it into ``label/manifest.json``, the console
and the logs. ``url_credential`` says what a URL holds in any of these four parts (the
config refuses it, naming the part but never its value), and ``redact_urls`` replaces
the secret parts of every URL in a text with ``***`` (the CLI's error lines and its
traceback log). ``redact_logger`` puts the same redaction on a library's logger
(httpx logs every request's URL at INFO).
"""

from __future__ import annotations

import logging
import re
from urllib.parse import parse_qsl, urlsplit

KEY_PARAMS = frozenset(
    {"key", "api_key", "apikey", "api-key", "access_token", "token", "auth", "secret",
     "password", "sig", "signature", "x-api-key", "client_secret"}
)  # fmt: skip
"""Query parameters (lower-cased) whose value is a credential."""

_URL = re.compile(r"[a-zA-Z][a-zA-Z0-9+.-]*://[^\s'\"<>]+")
_USERINFO = re.compile(r"^([a-zA-Z][a-zA-Z0-9+.-]*://)[^/?#@]*@")
_PARAM = re.compile(r"([?&;#])([^=&;#/?]+)=([^&;#]*)")


def url_credential(url: str) -> str | None:
    """What credential ``url`` holds (``"user info"``, ``"query parameter 'key'"``,
    ``"fragment parameter 'key'"``, ``"path parameter 'key'"``), or None."""
    if not url:
        return None
    try:
        parts = urlsplit(url)
    except ValueError:
        return None
    if parts.username is not None or parts.password is not None or "@" in parts.netloc:
        return "user info (user:password@)"
    for where, text in (("query", parts.query), ("fragment", parts.fragment)):
        for name, _ in parse_qsl(text, keep_blank_values=True):
            if name.strip().lower() in KEY_PARAMS:
                return f"{where} parameter {name!r}"
    for segment in parts.path.split("/"):
        for param in segment.split(";")[1:]:
            name = param.partition("=")[0]
            if name.strip().lower() in KEY_PARAMS:
                return f"path parameter {name!r}"
    return None


def redact_urls(text: str) -> str:
    """``text`` with the user info and key-like query, fragment and path-parameter
    values of every URL as ``***``."""

    def one(m: re.Match) -> str:
        url = _USERINFO.sub(r"\1***@", m.group(0))
        return _PARAM.sub(
            lambda p: (
                f"{p.group(1)}{p.group(2)}=***" if p.group(2).lower() in KEY_PARAMS else p.group(0)
            ),
            url,
        )

    return _URL.sub(one, text)


class _RedactUrls(logging.Filter):
    """Rewrites a record's message with ``redact_urls`` (the arguments merged in first)."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        redacted = redact_urls(message)
        if redacted != message:
            record.msg, record.args = redacted, None
        return True


def redact_logger(name: str) -> None:
    """Redact the URLs in every record of logger ``name`` (once per logger)."""
    logger = logging.getLogger(name)
    if not any(isinstance(f, _RedactUrls) for f in logger.filters):
        logger.addFilter(_RedactUrls())
