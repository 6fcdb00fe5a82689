"""What the service writes to its logs: tokens never appear in them."""

from __future__ import annotations

import logging
import re

from .auth import TOKEN_PREFIX

#: the words that make a query parameter's name look secret (``?token=``, ``?api_key=``, ...)
SECRET_NAMES = ("token", "key", "secret", "passw", "pwd", "auth", "credential", "signature", "session")
REDACTED = "[redacted]"


class RedactTokens(logging.Filter):
    """Keeps token-shaped values out of a log record: the value of every query parameter whose
    name looks secret, Bearer and Basic credentials, Pharos tokens, and the literal ``secrets``
    (the admin token, whatever its shape). The record's args stay args (uvicorn's access log
    formatter reads them), each cleaned on its own."""

    pattern = re.compile(
        rf"((?<=[?&;])[\w.%~-]*(?:{'|'.join(SECRET_NAMES)})[\w.%~-]*=)[^&;#\s\"']*"
        r"|(\b(?-i:[Bb]earer|Basic)\s+)[\w.~+/=-]+"  # not "basic" the word
        rf"|{TOKEN_PREFIX}[\w-]{{40,}}",  # auth.new_token: the prefix and 43 url-safe characters
        re.IGNORECASE,
    )

    def __init__(self) -> None:
        super().__init__()
        self.secrets: set[str] = set()

    def clean(self, text: str) -> str:
        for secret in self.secrets:
            text = text.replace(secret, REDACTED)
        return self.pattern.sub(lambda m: (m.group(1) or m.group(2) or "") + REDACTED, text)

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(self.clean(a) if isinstance(a, str) else a for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: self.clean(v) if isinstance(v, str) else v for k, v in record.args.items()}
        if isinstance(record.msg, str):
            record.msg = self.clean(record.msg)
        return True


_redact = RedactTokens()


def install_redaction(*secrets: str | None) -> None:
    """Clean every log record of this process as it is made, and add ``secrets`` to what is
    redacted literally. A record factory, not a filter: a logger's filter misses the records of
    its children (``pharos.service``), and a handler's misses the handlers made later (uvicorn
    configures its own when it starts)."""
    _redact.secrets.update(s for s in secrets if s)
    make = logging.getLogRecordFactory()
    if getattr(make, "redacts", False):
        return

    def factory(*args, **kwargs) -> logging.LogRecord:
        record = make(*args, **kwargs)
        _redact.filter(record)
        return record

    factory.redacts = True  # type: ignore[attr-defined]
    logging.setLogRecordFactory(factory)
