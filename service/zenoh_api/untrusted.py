"""Text that came over the network, made safe to print on an operator's terminal.

A reason, a fault or an actuator name in a payload is whatever the sender put there.
Printed raw, an escape sequence in it can move the cursor, rewrite earlier lines, set
the window title or hide text; bidirectional overrides can reorder what is shown. The
CLI prints such text only through :func:`printable`.
"""

from __future__ import annotations

import unicodedata

# Unicode bidirectional embedding, override and isolate controls (category Cf): shown
# escaped like control characters, the rest of Cf (e.g. zero-width joiners) is harmless.
_BIDI_CONTROLS = frozenset(
    "\u061c\u200e\u200f\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069"
)
# Controls (C0, DEL, C1) and the line and paragraph separators, which break a line.
_ESCAPED_CATEGORIES = frozenset({"Cc", "Zl", "Zp"})


def printable(text: str) -> str:
    """``text`` with every control character (C0, DEL, C1, bidi, line breaks) escaped.

    Each one becomes its visible escape (``\\x1b``, ``\\u202e``), so nothing is hidden
    and nothing reaches the terminal as a control.
    """
    if text.isprintable() and not _BIDI_CONTROLS.intersection(text):
        return text
    out = []
    for char in text:
        if unicodedata.category(char) in _ESCAPED_CATEGORIES or char in _BIDI_CONTROLS:
            code = ord(char)
            out.append(f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}")
        else:
            out.append(char)
    return "".join(out)
