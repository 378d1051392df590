"""Text for the dashboard's markdown and HTML: escaping of every user-supplied string."""

from __future__ import annotations

import html
import re

_MD_SYNTAX = re.compile(r"([\\`*_{}\[\]()#+!|~>-])")


def md_text(x: object) -> str:
    """User-supplied text (a prompt, a reviewer's name, an error echoing either) for viser's
    markdown, which renders raw HTML: ``&``, ``<`` and ``>`` escaped (no tag can form; quotes
    stay as typed: escaped, the panel showed "&#x27;" in a prompt's echo), then markdown syntax
    neutralised, so it shows as typed and can neither run a script nor restyle the panel."""
    return _MD_SYNTAX.sub(r"\\\1", html.escape(str(x), quote=False))
