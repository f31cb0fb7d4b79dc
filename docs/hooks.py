"""MkDocs hook: links from a page to a repository file outside docs/ (source code, presets,
the top-level README); and the small Markdown reader ``tests/test_docs.py`` shares.

On GitHub such a link (``../dualarm_qp/plants/plant.py``) opens the file. MkDocs only knows the
files in docs/ it builds, so for the site the hook rewrites every relative link whose target exists
but is not on the site (outside docs/, or excluded from it, as the figure scripts are): to
``<repo_url>/blob/main/<path>`` when mkdocs.yml sets ``repo_url``, else to its text alone. A
target that does not exist is left as it is, so ``mkdocs build --strict`` reports it.

It also lets one docstring form through the strict build: a Google ``Args:`` entry naming
several parameters (``lin_speed, ang_speed: m/s and rad/s``), which reads and renders well but
which griffe takes for one parameter missing from the signature. Every other griffe warning
(a parameter really missing, a broken entry) still fails the build.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

# [text](target) and ![alt](target); the target has no spaces (an optional "title" follows).
LINK = re.compile(r"(!?)\[((?:[^\[\]]|\[[^\]]*\])*)\]\(<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})\s*([^`\s]*)[^`]*$")
CODE_SPAN = re.compile(r"(`+)(?:.+?)\1")
EXTERNAL = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")  # https:, mailto:, ...


# griffe's warning for an entry "a, b: ..." (names joined by ", ")
MULTI_NAME_ENTRY = re.compile(r"Parameter '\w+(?:, \w+)+' does not appear in the function")


def _not_a_multi_name_entry(record: logging.LogRecord) -> bool:
    return MULTI_NAME_ENTRY.search(record.getMessage()) is None


@dataclass
class CodeBlock:
    info: str  # the fence's info string's first word ("python", "bash", "")
    start: int  # line number of the opening fence (1-based)
    before: str  # the line just above the opening fence
    text: str  # the block's content


def scan(text: str) -> tuple[list[tuple[int, str]], list[CodeBlock]]:
    """Split Markdown into its lines outside fenced code ``(line number, line)`` and its fenced
    code blocks. A fence closes on the same character repeated at least as often, with
    nothing after it (CommonMark), so a ```` fence can hold ``` lines."""
    prose, blocks = [], []
    lines = text.split("\n")
    fence = None  # (char, length, block) while inside a fenced block
    body: list[str] = []
    for no, line in enumerate(lines, 1):
        m = FENCE.match(line)
        if fence is None:
            if m:
                run, info = m.group(1), m.group(2)
                before = lines[no - 2] if no >= 2 else ""
                fence = (run[0], len(run), CodeBlock(info, no, before, ""))
                body = []
            else:
                prose.append((no, line))
            continue
        char, length, block = fence
        if m and m.group(1)[0] == char and len(m.group(1)) >= length and not m.group(2):
            block.text = "\n".join(body) + "\n"
            blocks.append(block)
            fence = None
        else:
            body.append(line)
    return prose, blocks


def line_links(line: str) -> Iterator[re.Match]:
    """The links of one line that do not start inside an inline code span (a code span inside
    a link's text is fine). The match's groups are ``(bang, text, target)``."""
    spans = [m.span() for m in CODE_SPAN.finditer(line)]
    pos = 0
    while True:
        m = LINK.search(line, pos)
        if m is None:
            return
        inside = next((e for s, e in spans if s <= m.start() < e), None)
        if inside is not None:
            pos = inside
            continue
        yield m
        pos = m.end()


def links(text: str) -> Iterator[tuple[int, re.Match]]:
    """Every Markdown link and image outside code: ``(line number, match)``."""
    for no, line in scan(text)[0]:
        for link in line_links(line):
            yield no, link


def _rewrite(markdown: str, page_dir: Path, docs_dir: Path, repo_root: Path, repo_url, on_site):
    """``on_site(path)``: whether a file under docs/ is part of the built site."""

    def fix(m: re.Match) -> str:
        bang, label, target = m.groups()
        if EXTERNAL.match(target) or target.startswith(("#", "/")):
            return m.group(0)
        resolved = (page_dir / target.split("#", 1)[0]).resolve()
        if not resolved.exists() or not resolved.is_relative_to(repo_root):
            return m.group(0)  # mkdocs reports it (or it is not ours to rewrite)
        if resolved.is_relative_to(docs_dir) and (resolved.is_dir() or on_site(resolved)):
            return m.group(0)
        if not repo_url:
            return label
        kind = "tree" if resolved.is_dir() else "blob"
        rel = resolved.relative_to(repo_root).as_posix()
        return f"{bang}[{label}]({repo_url.rstrip('/')}/{kind}/main/{rel})"

    lines = markdown.split("\n")
    for no, line in scan(markdown)[0]:
        out, pos = [], 0
        for link in line_links(line):
            out += [line[pos : link.start()], fix(link)]
            pos = link.end()
        lines[no - 1] = "".join([*out, line[pos:]])
    return "\n".join(lines)


def on_page_markdown(markdown, page, config, files):
    docs_dir = Path(config["docs_dir"]).resolve()
    repo_root = Path(config["config_file_path"]).resolve().parent
    page_dir = (docs_dir / page.file.src_uri).parent

    def on_site(path: Path) -> bool:
        f = files.get_file_from_path(path.relative_to(docs_dir).as_posix())
        return f is not None and not f.inclusion.is_excluded()

    return _rewrite(markdown, page_dir, docs_dir, repo_root, config.get("repo_url"), on_site)


def on_config(config):
    # mkdocstrings relocates griffe's logger under mkdocs'; a filter there drops the record
    # before the strict build counts it
    logger = logging.getLogger("mkdocs.plugins.griffe")
    if _not_a_multi_name_entry not in logger.filters:
        logger.addFilter(_not_a_multi_name_entry)
    return config
