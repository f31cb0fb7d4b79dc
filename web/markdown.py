"""Text from outside the program (device ids, file names, URDF joint names, error messages)
as literal text inside the panel's Markdown.

viser renders Markdown with raw HTML enabled and unsanitised (script tags included), so a
device id such as ``<img src=x onerror=...>`` or ``[click](javascript:...)`` would be markup,
not text. `escape` backslash-escapes every character that can start markup in running
text (CommonMark makes each an ordinary character when escaped: ``<`` and ``&`` too, so no
tag or entity can start), folds line breaks and other control characters into spaces (a new
line could start a heading or a list), and escapes what would start a block at the start of
the text (``-``, ``=``, ``1.``). Characters that cannot start markup mid-line (``-``, ``.``,
``:``, ``/``, an underscore inside a word) stay as they are, so ``tcp://127.0.0.1:5562`` and
``handover_omni`` read the same in the Markdown source and on screen. The result is for
running text, not for inside a code span.
"""

from __future__ import annotations

import re

ALWAYS = frozenset('\\`*{}[]()<>#+!|~&"^$')  # markup anywhere on a line
_BLOCK_START = re.compile(r"^(\s*)([-=]|\d+[.)])")


def escape(text: object, limit: int | None = 200) -> str:
    """``text`` (any object, via ``str``) as literal Markdown text, cut to ``limit``
    characters (None: uncut) before escaping, with an ellipsis if cut."""
    s = str(text)
    if limit is not None and len(s) > limit:
        s = s[: max(limit - 1, 0)] + "…"
    chars = [" " if _control(ch) else ch for ch in s]
    out = []
    for i, ch in enumerate(chars):
        if ch in ALWAYS:
            out.append("\\" + ch)
        elif ch == "_":
            inside = 0 < i < len(chars) - 1 and chars[i - 1].isalnum() and chars[i + 1].isalnum()
            out.append("_" if inside else "\\_")  # an underscore inside a word is no emphasis
        else:
            out.append(ch)
    text = "".join(out)
    m = _BLOCK_START.match(text)
    if m:  # a list item, a setext underline: escape its marker (the last character matched)
        k = m.end() - 1
        text = text[:k] + "\\" + text[k:]
    return text


def _control(ch: str) -> bool:
    o = ord(ch)
    return o < 32 or 0x7F <= o < 0xA0 or ch in "\u2028\u2029"


__all__ = ["escape"]
