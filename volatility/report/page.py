"""A self-contained static HTML page: sections, figures, videos, tables and command lines.

The page opens from disk in any browser with no server and no network: the CSS is inline, there
is no JavaScript, and every image or video is a file *beside the page*, referenced by a relative
path. :meth:`Report.write` refuses to write a page that references a file missing from its
folder, and writes it atomically::

    from volatility.report.page import Report

    report = Report(title="Swing-up volatility", intro="Twenty runs, N_e = 1 and 20.")
    report.section("Figure 6: N_e = 1", text="Q and the decision changes of single networks.")
    report.figure("fig6a.png", caption="max_a Q at the last update")
    report.video("movie.mp4", caption="an evaluation episode")
    report.table(header=["N_e", "mean churn"], rows=[[1, "0.3161"], [20, "0.1247"]])
    report.commands(["volatility analyze runs/fig67"])
    report.write("runs/fig67/analysis")               # -> runs/fig67/analysis/index.html

:func:`referenced_files` reads the files a written page refers to back out of its HTML.
"""

from __future__ import annotations

import html
import os
import shlex
import unicodedata
from collections.abc import Iterable, Sequence
from datetime import datetime, timezone
from html.parser import HTMLParser
from pathlib import Path, PurePosixPath, PureWindowsPath
from urllib.parse import quote, unquote

from agents.core.text import printable

__all__ = ["Report", "format_table", "referenced_files", "VIDEO_TYPES", "shell_quote", "shell_join",
           "shell_comment", "unsafe_in_shell"]

VIDEO_TYPES = {".mp4": "video/mp4", ".webm": "video/webm"}
"""Suffixes :meth:`Report.video` shows in a ``<video>`` element (``.gif`` is an image)."""

CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Helvetica, Arial, sans-serif;
       line-height: 1.45; color: #1b1b1b; background: #fff; margin: 0 auto; padding: 1em 1.5em;
       max-width: 70em; }
h1 { font-size: 1.7em; margin-bottom: 0.3em; }
h2 { font-size: 1.3em; margin-top: 2em; border-bottom: 1px solid #ccc; padding-bottom: 0.2em; }
nav ul { padding-left: 1.2em; margin: 0.3em 0; }
figure { margin: 1.2em 0; }
img, video { max-width: 100%; height: auto; display: block; }
figcaption, caption { font-size: 0.92em; color: #444; margin-top: 0.4em; text-align: left; }
caption { caption-side: bottom; }
table { border-collapse: collapse; margin: 1em 0; font-variant-numeric: tabular-nums; }
th, td { border: 1px solid #ccc; padding: 0.3em 0.7em; }
th { background: #f2f2f2; }
td.number { text-align: right; }
pre { background: #f6f6f6; border: 1px solid #ddd; padding: 0.7em 1em; overflow-x: auto;
      white-space: pre; font-size: 0.9em; }
code { font-family: ui-monospace, "SFMono-Regular", Menlo, Consolas, monospace; }
footer { margin-top: 3em; border-top: 1px solid #ccc; padding-top: 0.5em; font-size: 0.85em;
         color: #666; }
"""


# --- command lines safe to paste ---------------------------------------------------------------

_UNSAFE_CATEGORIES = ("Cc", "Cf", "Cs", "Zl", "Zp")
"""Control and format characters (newline, CR, NUL, ESC, bidirectional overrides...), surrogates
(a file name that is not UTF-8) and line or paragraph separators: any of them in a pasted line
can end a command or a comment early, drive the terminal, or hide what the line does."""


def unsafe_in_shell(text: object) -> str | None:
    """The first character of ``text`` that must not reach a pasted command line (as ``\\n``,
    ``\\x1b``, ``\\u202e``...), or ``None`` when there is none."""
    for char in str(text):
        if unicodedata.category(char) in _UNSAFE_CATEGORIES:
            return printable(char)
    return None


def shell_quote(value: object) -> str:
    """``value`` as one shell word (:func:`shlex.quote`); ValueError if it holds a character that
    :func:`unsafe_in_shell` finds (quoting would keep it, but a pasted line must be one line)."""
    text = str(value)
    char = unsafe_in_shell(text)
    if char:
        raise ValueError(f"{printable(text)} holds the control character {char}")
    return shlex.quote(text)


def shell_join(argv: Iterable[object]) -> str:
    """A command line from its words, each quoted with :func:`shell_quote` (ValueError if one
    holds a control character)."""
    return " ".join(shell_quote(word) for word in argv)


def shell_comment(text: object) -> str:
    """``# text`` as one comment line: every character :func:`unsafe_in_shell` finds is written
    as an escape (``\\n``...), so the comment cannot end early and start a command."""
    return "# " + printable(text)


def _escape(text: object, lines: bool = False) -> str:
    """``text`` as HTML text or attribute: control characters (which ``html.escape`` keeps:
    ESC, BEL, NUL, C1, bidirectional overrides, line breaks...) shown as escapes first; with
    ``lines``, the line breaks of a block (preformatted text) kept."""
    return html.escape(printable(text, lines=lines), quote=True)


def _paragraphs(text: str) -> list[str]:
    """``<p>`` elements: paragraphs are separated by blank lines."""
    blocks = [" ".join(b.split()) for b in str(text).replace("\r\n", "\n").split("\n\n")]
    return [f"<p>{_escape(b)}</p>" for b in blocks if b]


def _is_number(value: object) -> bool:
    if isinstance(value, bool):
        return False
    if isinstance(value, (int, float)):
        return True
    try:
        float(str(value))
    except ValueError:
        return str(value).strip() in ("-", "")
    return True


def _check_path(path: str | os.PathLike[str]) -> str:
    """A file reference as a POSIX path relative to the page's folder; ValueError otherwise."""
    text = os.fspath(path)
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"a file reference must be a non-empty relative path, got {path!r}")
    if "://" in text or text.startswith(("data:", "javascript:", "mailto:", "//")):
        raise ValueError(f"{text!r} is a URL: the page references only files in its own folder")
    if PureWindowsPath(text).drive or PurePosixPath(text).is_absolute() or text.startswith("\\"):
        raise ValueError(f"{text!r} is an absolute path: give a path relative to the page's "
                         "folder (the page must keep working when the folder is moved)")
    posix = PurePosixPath(text.replace("\\", "/"))
    if ".." in posix.parts:
        raise ValueError(f"{text!r} leaves the page's folder ('..'): copy the file into the "
                         "folder and reference it there")
    if str(posix) == ".":
        raise ValueError(f"{text!r} names the folder, not a file")
    return str(posix)


class Report:
    """One static HTML page, built block by block and written with :meth:`write`.

    Every text is escaped, so any string is safe to pass. File references (:meth:`figure`,
    :meth:`video`, :meth:`link`) are paths relative to the folder the page is written into;
    absolute paths, URLs and ``..`` are refused when added, missing files when written.
    """

    def __init__(self, title: str, intro: str = "", *, generated: datetime | None = None):
        self.title = str(title)
        self.intro = str(intro)
        self.generated = generated
        """The footer's time (default: when the page is rendered), shown in UTC."""
        self._blocks: list[str] = []
        self._sections: list[tuple[str, str]] = []  # (anchor id, title) for the contents
        self._files: list[str] = []

    # -- blocks ---------------------------------------------------------------------------------

    def section(self, title: str, text: str = "") -> Report:
        """Start a section: a heading (listed in the contents) and optional paragraphs."""
        anchor = f"s{len(self._sections) + 1}"
        self._sections.append((anchor, str(title)))
        self._blocks.append(f'<h2 id="{anchor}">{_escape(title)}</h2>')
        if text:
            self.text(text)
        return self

    def text(self, text: str) -> Report:
        """Paragraphs of plain text (separated by blank lines)."""
        self._blocks.extend(_paragraphs(text))
        return self

    def figure(self, path: str | os.PathLike[str], caption: str | None = None,
               alt: str | None = None) -> Report:
        """An image (PNG, SVG, GIF, JPEG...), scaled to the page width; a click opens it full
        size. ``path`` is relative to the page's folder."""
        ref = self._reference(path)
        alt_text = alt if alt is not None else (caption or PurePosixPath(ref).name)
        body = (f'<a href="{_url(ref)}"><img src="{_url(ref)}" alt="{_escape(alt_text)}" '
                'loading="lazy"></a>')
        self._blocks.append(_figure(body, caption))
        return self

    def video(self, path: str | os.PathLike[str], caption: str | None = None) -> Report:
        """A movie: ``<video controls>`` for ``.mp4`` and ``.webm``, an image for ``.gif``."""
        ref = _check_path(path)
        suffix = PurePosixPath(ref).suffix.lower()
        if suffix == ".gif":
            return self.figure(ref, caption)
        if suffix not in VIDEO_TYPES:
            raise ValueError(f"video() shows .mp4, .webm or .gif files, not {ref!r}")
        ref = self._reference(ref)
        body = (f'<video controls preload="metadata">'
                f'<source src="{_url(ref)}" type="{VIDEO_TYPES[suffix]}">'
                f'This browser cannot play the video: <a href="{_url(ref)}">{_escape(ref)}</a>'
                "</video>")
        self._blocks.append(_figure(body, caption))
        return self

    def link(self, path: str | os.PathLike[str], text: str | None = None,
             description: str = "") -> Report:
        """A paragraph with a link to a file in the page's folder (e.g. the data)."""
        ref = self._reference(path)
        after = f" {_escape(description)}" if description else ""
        self._blocks.append(f'<p><a href="{_url(ref)}">{_escape(text or ref)}</a>{after}</p>')
        return self

    def table(self, header: Sequence[object], rows: Iterable[Sequence[object]],
              caption: str | None = None) -> Report:
        """A table; numeric cells (and ``-`` for missing numbers) are right-aligned."""
        header = list(header)
        lines = ["<table>"]
        if caption:
            lines.append(f"<caption>{_escape(caption)}</caption>")
        lines.append("<thead><tr>" + "".join(f"<th>{_escape(h)}</th>" for h in header)
                     + "</tr></thead>")
        lines.append("<tbody>")
        for i, row in enumerate(rows):
            row = list(row)
            if header and len(row) != len(header):
                raise ValueError(f"table row {i} has {len(row)} cells for {len(header)} columns")
            cells = "".join(f'<td class="number">{_escape(c)}</td>' if _is_number(c)
                            else f"<td>{_escape(c)}</td>" for c in row)
            lines.append(f"<tr>{cells}</tr>")
        lines.append("</tbody></table>")
        self._blocks.append("\n".join(lines))
        return self

    def bullets(self, items: Iterable[str]) -> Report:
        """A bulleted list of plain-text items."""
        entries = "".join(f"<li>{_escape(item)}</li>" for item in items)
        if entries:
            self._blocks.append(f"<ul>{entries}</ul>")
        return self

    def preformatted(self, text: str) -> Report:
        """Text shown as is, in a fixed-width font (a printed table, a log, notes)."""
        self._blocks.append(f"<pre>{_escape(str(text).rstrip(), lines=True)}</pre>")
        return self

    def commands(self, lines: Iterable[str]) -> Report:
        """Command lines in a code block, one per line, ready to copy into a shell.

        Build each line with :func:`shell_join` and comments with :func:`shell_comment`. A line
        that holds a control character (a newline would start another command when pasted; see
        :func:`unsafe_in_shell`) is shown as a comment saying it was withheld.
        """
        shown = []
        for line in lines:
            char = unsafe_in_shell(line)
            shown.append(str(line) if char is None else shell_comment(
                f"a line was withheld here: it holds the control character {char}, so it is not "
                "safe to paste into a shell"))
        text = "\n".join(shown)
        self._blocks.append(f'<pre class="commands"><code>{_escape(text, lines=True)}</code>'
                            "</pre>")
        return self

    # -- output ---------------------------------------------------------------------------------

    @property
    def files(self) -> list[str]:
        """The files the page references, relative to its folder, in order of first use."""
        return list(self._files)

    def render(self) -> str:
        """The whole page as HTML text."""
        from volatility import __version__

        when = (self.generated or datetime.now(timezone.utc)).astimezone(timezone.utc)
        parts = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
                 '<meta name="viewport" content="width=device-width, initial-scale=1">',
                 f'<meta name="generator" content="crowd-volatility {_escape(__version__)}">',
                 f"<title>{_escape(self.title)}</title>", f"<style>{CSS}</style>", "</head>",
                 "<body>", "<header>", f"<h1>{_escape(self.title)}</h1>",
                 *_paragraphs(self.intro), "</header>"]
        if len(self._sections) > 1:
            entries = "".join(f'<li><a href="#{a}">{_escape(t)}</a></li>'
                              for a, t in self._sections)
            parts.append(f"<nav><strong>Contents</strong><ul>{entries}</ul></nav>")
        parts += ["<main>", *self._blocks, "</main>"]
        parts.append(f"<footer>Generated {when:%Y-%m-%d %H:%M:%S} UTC by crowd-volatility "
                     f"{_escape(__version__)}.</footer>")
        parts += ["</body>", "</html>", ""]
        return "\n".join(parts)

    def write(self, folder: str | os.PathLike[str], name: str = "index.html") -> Path:
        """Write the page as ``folder/name`` and return its path.

        Raises ValueError naming the first referenced file that is not a file inside ``folder``
        (then nothing is written). The page goes to a temporary file in ``folder`` first and is
        moved over ``name`` with :func:`os.replace`, so readers see the old page or the new one.
        """
        folder = Path(folder)
        if not name or PurePosixPath(name).name != name or "\\" in name or name in (".", ".."):
            raise ValueError(f"name must be a plain file name, got {name!r}")
        resolved = folder.resolve()
        for ref in self._files:
            target = folder / ref
            if not target.is_file() or not target.resolve().is_relative_to(resolved):
                raise ValueError(f"the page references {ref}, which is not a file in {folder}: "
                                 "write the file there first or drop it from the report")
        from volatility.data.outputs import staged_file

        data = self.render().encode("utf-8", "backslashreplace")  # a non-UTF-8 folder name
        with staged_file(folder / name) as temporary:
            temporary.write_bytes(data)
        return folder / name

    def _reference(self, path: str | os.PathLike[str]) -> str:
        ref = _check_path(path)
        if ref not in self._files:
            self._files.append(ref)
        return ref


def format_table(header: tuple[str, ...], rows: list[tuple[str, ...]]) -> str:
    """A table as ``volatility analyze`` prints it: right-aligned columns, two spaces apart."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(row, widths)) for row in rows]
    return "\n".join(lines)


def _figure(body: str, caption: str | None) -> str:
    caption_html = f"<figcaption>{_escape(caption)}</figcaption>" if caption else ""
    return f"<figure>{body}{caption_html}</figure>"


def _url(ref: str) -> str:
    """A relative path as an (escaped) URL: ``fig 1#a.png`` -> ``fig%201%23a.png``."""
    return _escape(quote(ref, safe="/"))


class _References(HTMLParser):
    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.found: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        for key, value in attrs:
            if key in ("src", "href", "poster") and value and not value.startswith("#"):
                self.found.append(unquote(value))

    handle_startendtag = handle_starttag


def referenced_files(html_text: str) -> list[str]:
    """Every ``src``/``href`` (and ``poster``) of a page, URL-decoded, in order, without
    duplicates; in-page anchors (``#...``) are left out. URLs come back as they are, so a check
    that each entry is a file beside the page also catches external references."""
    parser = _References()
    parser.feed(html_text)
    parser.close()
    return list(dict.fromkeys(parser.found))
