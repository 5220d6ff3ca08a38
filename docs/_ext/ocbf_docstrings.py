"""Read the package's docstrings as their authors meant them, without editing the code.

The docstrings use plain-text mathematics that reST reads otherwise:

- ``|x_i| <= 5`` or ``||u||`` (an absolute value, a norm) is a reST *substitution reference*:
  every ``|`` outside literals and tables is escaped;
- a formula set off by indentation after a blank line (``min ||u_0 - u_ref||^2 ...``) is a
  reST block quote whose uneven indentation is an error: such a block is made a literal block;
- a simple table whose text runs into a column gap is malformed: it is shown as a literal
  block, as it reads in the source;
- an ``Attributes:`` entry for several names (``lam_x, lam_g: the multipliers``, also with a
  note per name, ``df_within (N - k), df_total (N - 1): degrees of freedom``) is written once
  per name, as napoleon does for ``Args:`` (otherwise all but the last name are read as a
  type);
- napoleon reads the first line of an attribute's or a property's docstring, ``"Longest
  horizon accepted: the problem ..."``, as ``type: description``: a "type" that is prose (two
  words side by side, not joined by ``|`` or ``or``) is put back in front of the description.

Each docstring changed by the last two rules is listed by ``sphinx-build -v`` (INFO) so that
its owner can fix the source (mark the block with ``::``, widen the column).
"""

from __future__ import annotations

import re

from sphinx.util import logging

logger = logging.getLogger(__name__)

_SECTION = re.compile(r"^\s*[A-Z][A-Za-z ]*:\s*$")  # Google section header ("Args:")
_LITERAL = re.compile(r"(``.+?``|:math:`[^`]*`)")
_TABLE = re.compile(r"^\s*(\||\+[-=+]+\+?\s*$)")
_BORDER = re.compile(r"^\s*=+( +=+)+\s*$")  # border of a simple table


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def _escape_bars(line: str) -> str:
    if "|" not in line or _TABLE.match(line):
        return line
    parts = _LITERAL.split(line)
    for i in range(0, len(parts), 2):  # even parts are outside literals
        parts[i] = re.sub(r"(?<!\\)\|", r"\\|", parts[i])
    return "".join(parts)


def _malformed_tables(lines: list[str]) -> list[str]:
    """``lines`` with every simple table that has text in a column gap made a literal block."""
    out: list[str] = []
    i = 0
    while i < len(lines):
        if not _BORDER.match(lines[i]):
            out.append(lines[i])
            i += 1
            continue
        border = lines[i]
        gaps = [j for j, c in enumerate(border.rstrip()) if c == " " and j >= _indent(border)]
        end, n_borders = i + 1, 1
        while end < len(lines) and lines[end].strip():
            n_borders += bool(_BORDER.match(lines[end]))
            end += 1
        table = lines[i:end]
        bad = any(
            not _BORDER.match(row) and any(j < len(row) and row[j] != " " for j in gaps)
            for row in table
        )
        if bad and n_borders >= 2:
            ind = " " * _indent(border)
            out.extend([ind + "::", ""] + ["    " + row for row in table])
        else:
            out.extend(table)
        i = end
    return out


_ATTR_HEADER = re.compile(r"^(\s*)Attributes:\s*$")
_NAME_NOTE = r"\w+(?:\s*\([^)]*\))?"  # a name with an optional note: "df_within (N - k)"
_MULTI_ENTRY = re.compile(rf"^(\s+)({_NAME_NOTE}(?:,\s*{_NAME_NOTE})+):(\s.*|)$")
_ONE = re.compile(r"(\w+)(?:\s*\(([^)]*)\))?")


def _split_attribute_entries(lines: list[str]) -> list[str]:
    """Every ``a, b: desc`` entry of an ``Attributes:`` section as ``a: desc`` and ``b: desc``."""
    out: list[str] = []
    section: int | None = None  # indentation of the "Attributes:" header we are in
    i = 0
    while i < len(lines):
        line = lines[i]
        m = _ATTR_HEADER.match(line)
        if m:
            section = len(m.group(1))
            out.append(line)
            i += 1
            continue
        if section is not None and line.strip() and _indent(line) <= section:
            section = None
        entry = _MULTI_ENTRY.match(line) if section is not None else None
        if entry is None:
            out.append(line)
            i += 1
            continue
        ind, names, desc = entry.group(1), entry.group(2), entry.group(3)
        j = i + 1
        while j < len(lines) and (not lines[j].strip() or _indent(lines[j]) > len(ind)):
            j += 1
        while j > i + 1 and not lines[j - 1].strip():
            j -= 1
        rest = lines[i + 1 : j]
        for name, note in _ONE.findall(names):
            text = f" ({note}){desc}" if note else desc  # the note reads before the text
            out.append(f"{ind}{name}:{text}")
            out.extend(rest)
        i = j
    return out


def fix_lines(lines: list[str]) -> tuple[list[str], int]:
    """The docstring's lines with the rules applied, and how many blocks became literal."""
    lines = _split_attribute_entries(lines)
    fixed_tables = _malformed_tables(lines)
    n_tables = sum(1 for a in fixed_tables if a.strip() == "::") - sum(
        1 for a in lines if a.strip() == "::"
    )
    lines = fixed_tables
    out: list[str] = []
    literal_indent: int | None = None  # inside a literal block opened at this indentation
    prev_text: str | None = None  # last non-blank line outside literal blocks
    blank_before = False
    n_blocks = 0
    for line in lines:
        if not line.strip():
            out.append(line)
            blank_before = True
            continue
        ind = _indent(line)
        if literal_indent is not None:
            if ind > literal_indent:
                out.append(line)
                continue
            literal_indent = None
        if (
            blank_before
            and prev_text is not None
            and ind > _indent(prev_text)
            and not prev_text.rstrip().endswith("::")
            and not _SECTION.match(prev_text)
            and not prev_text.lstrip().startswith((".. ", "- ", "* "))
        ):
            # an indented formula after a paragraph: make it a literal block
            out.extend(["::", ""])
            n_blocks += 1
            literal_indent = _indent(prev_text)
            out.append(line)
            blank_before = False
            continue
        blank_before = False
        stripped = line.rstrip()
        if stripped.endswith("::") or line.lstrip().startswith(">>>"):
            literal_indent = ind
            head = stripped[:-2] if stripped.endswith("::") else stripped
            out.append(
                _escape_bars(head) + stripped[len(head) :] if stripped.endswith("::") else line
            )
            prev_text = line
            continue
        out.append(_escape_bars(line))
        prev_text = line
    return out, n_blocks + n_tables


def process_docstring(app, what, name, obj, options, lines: list[str]) -> None:
    fixed, n_blocks = fix_lines(list(lines))
    if n_blocks:
        logger.info("ocbf_docstrings: %s: %d block(s) shown as literal text", name, n_blocks)
    lines[:] = fixed


_PHRASE = re.compile(r"[\w'.)\]]\s+(?!or\b|\|)[\w(]")  # two words side by side: prose


def undo_phrase_types(app, what, name, obj, options, lines: list[str]) -> None:
    """After napoleon: ``:type: Some phrase`` of an attribute back into its first sentence."""
    if what not in {"attribute", "data", "property"}:
        return
    idx = [i for i, line in enumerate(lines) if line.startswith(":type: ")]
    if len(idx) != 1:
        return
    i = idx[0]
    phrase = lines[i][len(":type: ") :].strip()
    if not _PHRASE.search(phrase):
        return
    del lines[i]
    while i > 0 and i - 1 < len(lines) and not lines[i - 1].strip():
        del lines[i - 1]
        i -= 1
    first = next((j for j, line in enumerate(lines) if line.strip()), None)
    if first is None:
        lines[:] = [phrase]
    else:
        lines[first] = f"{phrase}: {lines[first].lstrip()}"


def setup(app):
    app.connect("autodoc-process-docstring", process_docstring, priority=100)
    app.connect("autodoc-process-docstring", undo_phrase_types, priority=900)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}
