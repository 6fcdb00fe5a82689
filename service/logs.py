"""What the service writes to its logs: tokens never appear in them."""

from __future__ import annotations

import logging
import re


class RedactTokens(logging.Filter):
    """Keep tokens out of logs (e.g. uvicorn's access log of ``?access_token=`` socket URLs)."""

    pattern = re.compile(r"((?i:access(?:_|%5F)token=|Bearer\s+))[^\s&\"']+|pharos_[A-Za-z0-9_-]{20,}")

    def _clean(self, text: str) -> str:
        return self.pattern.sub(lambda m: (m.group(1) or "") + "[redacted]", text)

    def filter(self, record: logging.LogRecord) -> bool:
        if record.args:
            record.args = tuple(self._clean(a) if isinstance(a, str) else a for a in record.args)
        if isinstance(record.msg, str):
            record.msg = self._clean(record.msg)
        return True


def install_redaction() -> None:
    for name in ("uvicorn.access", "uvicorn.error", "pharos", "fastapi"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactTokens) for f in logger.filters):
            logger.addFilter(RedactTokens())
