"""Passwords kept out of files, logs, MLflow and the terminal.

A store URL such as ``postgresql://alice:PASSWORD@host/db`` is kept without its password
(``without_password``) wherever it is written down, and shown with ``***`` in its place
(``redact``). Whoever opens the store again gives the password the way its driver looks for
one: libpq's ``PGPASSWORD`` or ``~/.pgpass`` for PostgreSQL, or ``MDD_STORAGE_PASSWORD``, which
``with_password`` puts back into a URL that has none.
"""

from __future__ import annotations

import os
import re

PASSWORD_ENV = "MDD_STORAGE_PASSWORD"
_CREDENTIALS = re.compile(r"(?P<head>[A-Za-z][A-Za-z0-9+.-]*://[^/:@\s]*:)(?P<password>[^@\s/]+)@")


def redact(text: str) -> str:
    """``text`` with the password of every URL in it replaced by ``***``."""
    return _CREDENTIALS.sub(lambda m: f"{m.group('head')}***@", str(text))


def without_password(url: str) -> str:
    """``url`` as it may be written down: user and host kept, the password gone."""
    return _CREDENTIALS.sub(lambda m: f"{m.group('head')[:-1]}@", url)


def with_password(url: str) -> str:
    """``url`` with ``MDD_STORAGE_PASSWORD`` as its password when it has a user and no password."""
    password = os.environ.get(PASSWORD_ENV)
    if not password or "://" not in url or _CREDENTIALS.search(url):
        return url
    from urllib.parse import quote

    scheme, rest = url.split("://", 1)
    auth, at, host = rest.partition("@")
    if not at or not auth:
        return url
    return f"{scheme}://{auth}:{quote(password, safe='')}@{host}"
