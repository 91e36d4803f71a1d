"""Keep API keys out of the logs, even when a client puts one where it does not belong.

The app itself logs only public key ids. But uvicorn's access log repeats every request
line, so a key sent in a URL (``?api_key=bldg_…``) would be written to disk, and its
error log repeats client-supplied text. :class:`RedactKeys` replaces anything shaped like
a key, and any ``Bearer`` credential, before a record is formatted; the lifespan hook
:func:`redact_keys_in_logs` installs it on uvicorn's loggers and the daemon's own, and on
their handlers and the root logger's, so the records of child loggers are redacted too.
"""

from __future__ import annotations

import logging
import re
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI

# bldg_<id>_<secret>: the secret is 43 URL-safe characters; shorter tails (a building id
# such as "bldg_house_1") are left alone.
_KEY = re.compile(r"bldg_([0-9A-Za-z-]*)_[A-Za-z0-9_-]{16,}")
_BEARER = re.compile(r"(?i)\bbearer\s+[^\s\"',;]+")
REDACTED = "[redacted]"
LOGGERS = ("uvicorn", "uvicorn.access", "uvicorn.error", "bldgctl")


def redact(text: str) -> str:
    """``text`` with every key-shaped token and bearer credential replaced."""
    text = _KEY.sub(lambda m: f"bldg_{m[1]}_{REDACTED}", text)
    return _BEARER.sub(f"Bearer {REDACTED}", text)


def _clean(value: Any) -> Any:
    return redact(value) if isinstance(value, str) else value


class RedactKeys(logging.Filter):
    """Redact the message and its string arguments; formatting (and uvicorn's access
    formatter, which reads the arguments) keeps working."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(_clean(a) for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: _clean(v) for k, v in record.args.items()}
        return True


def _add_once(target: logging.Filterer) -> None:
    if not any(isinstance(f, RedactKeys) for f in target.filters):
        target.addFilter(RedactKeys())


def install_redaction(names: tuple[str, ...] = LOGGERS) -> None:
    """Add one :class:`RedactKeys` to each named logger and to every handler of those
    loggers and of the root logger (idempotent).

    A logger's filters see only the records logged to that very logger, not those of
    its children (``bldgctl.cycle``, ``bldgctl.auth``, …) that propagate to its handlers;
    a handler's filters see every record it writes, whichever logger it came from.
    """
    for name in names:
        logger = logging.getLogger(name)
        _add_once(logger)
        for handler in logger.handlers:
            _add_once(handler)
    for handler in logging.getLogger().handlers:
        _add_once(handler)


@asynccontextmanager
async def redact_keys_in_logs(_app: FastAPI) -> AsyncIterator[None]:
    """Lifespan hook: by start-up uvicorn has configured its loggers; filter them."""
    install_redaction()
    yield
