"""Text safe to show: the one function every printed name, path and message passes through.

A run folder someone sends may have any name, and a run.json any string: printed raw, an ANSI
escape sequence recolours or rewrites the terminal, a bell rings, a carriage return or a
bidirectional override hides what follows. :func:`printable` shows all of them as escapes.
(:mod:`volatility` re-exports it as ``volatility.data.records.printable``.)
"""

from __future__ import annotations

import os
from typing import Any

__all__ = ["printable"]

_SHORT = {"\n": "\\n", "\r": "\\r", "\t": "\\t"}


def _escape(char: str) -> str:
    code = ord(char)
    if 0xDC80 <= code <= 0xDCFF:  # a byte that is not UTF-8, as surrogateescape keeps it
        return f"\\x{code - 0xDC00:02x}"
    if char in _SHORT:
        return _SHORT[char]
    if code < 0x100:
        return f"\\x{code:02x}"
    return f"\\u{code:04x}" if code < 0x10000 else f"\\U{code:08x}"


def printable(text: Any, *, lines: bool = False) -> str:
    """``text`` (a path or string; anything else as ``str``) safe to print and to write as
    UTF-8: every character that is not printable is shown as an escape (``\\x1b``, ``\\x07``,
    ``\\x9b``, ``\\u202e``, ``\\n``, ...): the C0 and C1 control characters, DEL, format and
    separator characters other than the space, lone surrogates (a folder name's bytes that are
    not UTF-8, which come from the operating system as surrogates, shown as the ``\\xNN`` of the
    byte). ``lines=True`` keeps the line breaks of a block of lines (a table)."""
    text = os.fspath(text) if isinstance(text, os.PathLike) else str(text)
    if isinstance(text, bytes):
        text = os.fsdecode(text)
    if text.isprintable():
        return text
    if lines:
        return "\n".join(printable(line) for line in text.split("\n"))
    return "".join(c if c.isprintable() else _escape(c) for c in text)
