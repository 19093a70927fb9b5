"""Build-time helpers of the docs site (``mkdocs.yml``); not published (``exclude_docs``), sources untouched.

1. A griffe extension for the API reference (``RstCompat``, in ``mkdocstrings`` options): the docstrings are Google
   style but use a few reST constructs that Markdown would show literally. Before mkdocstrings renders a docstring
   it rewrites

   * the roles ``:class:`~policies.base.Controller```, ``:func:`get_class``` (also ``:meth:``, ``:attr:``,
     ``:data:``, ``:mod:``, ``:exc:``, ``:obj:``) as code that links to the object when the site documents it (an
     optional cross-reference: an object outside the API reference stays plain code, without a warning);
   * reST simple tables (rows between ``====  ====`` borders) as Markdown tables;
   * ``#:`` comments above an attribute (Sphinx's attribute doc comments, ``#: the entry-point group ...``) as the
     attribute's docstring, which griffe does not read.

2. A mkdocs hook (``hooks``): a page's relative link to a file of the repository outside ``docs/`` (e.g.
   ``[CONTRIBUTING](../CONTRIBUTING.md)``, ``../examples/sweep-rfac-gains.toml``) works on GitHub but is no page of
   the site. If the file exists, the link becomes its text on the site (or a link into ``repo_url`` when that is
   set); a link to a missing file is left alone, so ``mkdocs build --strict`` still fails on it, as it does on any
   broken link between pages.
"""

from __future__ import annotations

import html
import os
import re
from typing import Any

import griffe

_ROLE = re.compile(r":(?:py:)?(class|func|meth|attr|data|mod|exc|obj):`([^`]+)`")
_BORDER = re.compile(r"^(\s*)(=+)((?: +=+)+)\s*$")


def _resolve(target: str, obj: griffe.Object) -> str:
    """The full path of ``target`` as seen from ``obj``: itself if dotted, else a member of the enclosing class or
    module of ``obj`` (the first that has it), else unchanged."""
    if "." in target:
        return target
    scope: Any = obj
    while scope is not None:
        member = scope.members.get(target) if not scope.is_alias else None
        if member is not None:
            return member.target_path if member.is_alias else member.path  # an import: where it is defined
        scope = scope.parent
    return target


def _role(match: re.Match[str], obj: griffe.Object) -> str:
    role, text = match.group(1), match.group(2).strip()
    explicit = re.fullmatch(r"(.*?)\s*<(.+)>", text)  # :func:`title <target>`
    if explicit:
        title, target = explicit.group(1), explicit.group(2)
    else:
        target = text.lstrip("~")
        title = target.rsplit(".", 1)[-1] if text.startswith("~") else target
    target = target.lstrip(".")
    if role in ("func", "meth") and not title.endswith(")"):
        title += "()"
    code = f"<code>{html.escape(title)}</code>"
    path = _resolve(target, obj)
    return f'<autoref identifier="{html.escape(path, quote=True)}" optional>{code}</autoref>'


def _cells(line: str, spans: list[tuple[int, int]]) -> list[str]:
    out = []
    for k, (start, end) in enumerate(spans):
        stop = len(line) if k == len(spans) - 1 else spans[k + 1][0]
        out.append(line[start:stop].strip())
    return out


def _table(lines: list[str], spans: list[tuple[int, int]], indent: str) -> list[str]:
    """Markdown rows of a reST simple table (``lines``: everything between the outer borders, header border
    included); a line with an empty first cell continues the row above."""
    rows: list[list[str]] = []
    header: list[str] | None = None
    for line in lines:
        if _BORDER.match(line):  # the border under the header
            header, rows = (rows[0] if rows else None), []
            continue
        if not line.strip():
            continue
        cells = _cells(line, spans)
        if rows and not cells[0]:
            rows[-1] = [f"{a} {b}".strip() for a, b in zip(rows[-1], cells)]
        else:
            rows.append(cells)
    head = header or [""] * len(spans)
    md = [head, ["---"] * len(spans), *rows]
    return [indent + "| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in md]


def _tables(text: str) -> str:
    lines = text.split("\n")
    out: list[str] = []
    i = 0
    while i < len(lines):
        m = _BORDER.match(lines[i])
        if not m:
            out.append(lines[i])
            i += 1
            continue
        border = lines[i]
        spans = [(s.start(), s.end()) for s in re.finditer(r"=+", border)]
        # the closing border: the next border line that is followed by a blank line or the end
        j, end = i + 1, None
        while j < len(lines):
            if lines[j].rstrip() == border.rstrip() and (j + 1 == len(lines) or not lines[j + 1].strip()):
                end = j
                break
            j += 1
        if end is None:  # not a table
            out.append(lines[i])
            i += 1
            continue
        if out and out[-1].strip():
            out.append("")
        out.extend(_table(lines[i + 1 : end], spans, m.group(1)))
        i = end + 1
    return "\n".join(out)


def _comment_docstring(obj: griffe.Object) -> str | None:
    """The ``#:`` comment lines right above the attribute ``obj``, without the markers, or None."""
    try:
        lines = obj.lines_collection[obj.filepath]  # type: ignore[index]
    except (KeyError, TypeError, ValueError):
        return None
    if not obj.lineno:
        return None
    found: list[str] = []
    i = obj.lineno - 2  # the line above (lineno is 1-based)
    while i >= 0 and lines[i].lstrip().startswith("#:"):
        found.insert(0, lines[i].lstrip()[2:].removeprefix(" "))
        i -= 1
    return "\n".join(found) if found else None


class RstCompat(griffe.Extension):
    """Rewrite reST roles and simple tables in every docstring once the package is loaded; ``#:`` comments."""

    def on_package(self, *, pkg: griffe.Module, loader: Any = None, **kwargs: Any) -> None:
        self._loader = loader
        self._walk(pkg, set())

    def _walk(self, obj: griffe.Object, seen: set[str]) -> None:
        if obj.path in seen:
            return
        seen.add(obj.path)
        if obj.docstring is None and obj.is_attribute:
            text = _comment_docstring(obj)
            if text is not None:
                obj.docstring = griffe.Docstring(
                    text,
                    lineno=obj.lineno,
                    parent=obj,
                    parser=getattr(self._loader, "docstring_parser", None),
                    parser_options=getattr(self._loader, "docstring_options", None),
                )
        if obj.docstring is not None:
            value = _tables(obj.docstring.value)
            obj.docstring.value = _ROLE.sub(lambda m: _role(m, obj), value)
        for member in obj.members.values():
            if not member.is_alias:
                self._walk(member, seen)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------------------------
# mkdocs hook: links to repository files outside docs/
# ---------------------------------------------------------------------------------------------------------------
_LINK = re.compile(r"(?<!!)\[([^\]]*)\]\(([^)\s]+)\)")
_FENCE = re.compile(r"^ *(```|~~~)")


def _outside_link(match: re.Match[str], page_dir: str, docs_dir: str, root: str, repo_url: str | None) -> str:
    text, url = match.group(1), match.group(2)
    if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", url) or url.startswith(("#", "/")):
        return match.group(0)
    path = url.split("#", 1)[0].split("?", 1)[0]
    target = os.path.normpath(os.path.join(page_dir, path))
    if os.path.commonpath([target, docs_dir]) == docs_dir or os.path.commonpath([target, root]) != root:
        return match.group(0)  # a page of the site (mkdocs checks it), or outside the repository
    if not os.path.exists(target):
        return match.group(0)  # broken: left for mkdocs to report
    if repo_url:
        rel = os.path.relpath(target, root).replace(os.sep, "/")
        return f"[{text}]({repo_url.rstrip('/')}/blob/HEAD/{rel})"
    return text


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    """Rewrite the links of ``page`` to existing repository files outside ``docs/`` (outside code blocks)."""
    docs_dir = os.path.abspath(config["docs_dir"])
    root = os.path.dirname(os.path.abspath(config["config_file_path"]))
    page_dir = os.path.dirname(os.path.join(docs_dir, page.file.src_path))

    def fix(match: re.Match[str]) -> str:
        return _outside_link(match, page_dir, docs_dir, root, config.get("repo_url"))

    out, fenced = [], False
    for line in markdown.split("\n"):
        if _FENCE.match(line):
            fenced = not fenced
        elif not fenced:
            parts = re.split(r"(`+[^`]*`+)", line)  # inline code (odd parts) stays as it is
            line = "".join(p if i % 2 else _LINK.sub(fix, p) for i, p in enumerate(parts))
        out.append(line)
    return "\n".join(out)
