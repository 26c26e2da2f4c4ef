"""Storage URLs that carry a password (``postgresql://user:PASSWORD@host/db``).

Where the URL comes from, in order: ``--storage URL``, ``--storage-file FILE`` (its first
non-empty line), the ``RLSWEEP_STORAGE`` environment variable, then the default (a SQLite
file in the tune folder). A password given on the command line is readable by every user of
the machine (``ps``), so rlsweep warns about it; the other two ways keep it out of ``ps``.

rlsweep never shows a storage password: every message, progress line, report page and file
that names a storage shows ``mask(url)`` (SQLAlchemy's ``render_as_string(hide_password=
True)``: the password becomes ``***``), and ``redact`` scrubs it from the text of errors
that come from the database driver. No JAX, no NumPy.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from urllib.parse import unquote

from rlsweep.config import ConfigError

ENV_VAR = "RLSWEEP_STORAGE"

# user:password@ in any scheme://, for strings SQLAlchemy cannot parse
_USERINFO = re.compile(r"(?P<head>[a-zA-Z][a-zA-Z0-9+.\-]*://[^:/@\s]*:)(?P<pw>[^@\s]*)(?=@)")


def password(url: str) -> str | None:
    """The password in ``url`` (decoded), or None."""
    try:
        from sqlalchemy.engine import (
            make_url,
        )  # the CLI imports this module; SQLAlchemy only for a URL

        pw = make_url(url).password
        return None if pw is None else str(pw)
    except Exception:  # not a SQLAlchemy URL: read the userinfo by hand
        m = _USERINFO.search(url)
        return unquote(m.group("pw")) if m and m.group("pw") else None


def mask(url: str) -> str:
    """``url`` with its password shown as ``***``."""
    if password(url) is None:
        return url
    try:
        from sqlalchemy.engine import make_url  # as password

        return make_url(url).render_as_string(hide_password=True)
    except Exception:
        return _USERINFO.sub(lambda m: m.group("head") + "***", url)


def redact(text: str, url: str | None) -> str:
    """``text`` with ``url`` masked and its password (raw and URL-encoded) replaced by
    ``***`` wherever else it appears (a driver's error message, say)."""
    if not url:
        return text
    text = text.replace(url, mask(url))
    pw = password(url)
    if pw:
        raw = _USERINFO.search(url)
        for form in {pw, raw.group("pw") if raw else pw}:
            if form:
                text = text.replace(form, "***")
    return text


def resolve_storage(arg: str | None, file: str | None, *, warn=None) -> str | None:
    """The storage URL a command should use (None: its default). ``arg``: ``--storage``;
    ``file``: ``--storage-file``; then ``$RLSWEEP_STORAGE``. ``warn(message)`` is told when
    the command line itself carries a password."""
    if arg and file:
        raise ConfigError("give --storage or --storage-file, not both")
    if arg:
        if password(arg) is not None and warn is not None:
            warn(
                "a password on the command line is visible to every user of this machine "
                f"(ps); put the URL in ${ENV_VAR} or a file for --storage-file instead"
            )
        return arg
    if file:
        try:
            lines = [s.strip() for s in Path(file).read_text().splitlines()]
        except OSError as e:
            raise ConfigError(f"--storage-file {file!r}: {e.strerror or e}") from None
        url = next((s for s in lines if s and not s.startswith("#")), None)
        if url is None:
            raise ConfigError(f"--storage-file {file!r} holds no storage URL")
        return url
    return os.environ.get(ENV_VAR) or None


__all__ = ["ENV_VAR", "mask", "password", "redact", "resolve_storage"]
