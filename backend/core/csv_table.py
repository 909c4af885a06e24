"""CSV files the product writes (run metrics, experiment reports), safe to open in a
spreadsheet.

A cell that begins with `=`, `+`, `-`, `@`, a tab or a carriage return is a formula to Excel,
LibreOffice and Google Sheets: a run or variant named `=HYPERLINK(…)` would run there. As
OWASP recommends, such text cells get a leading `'` (shown as text, not evaluated); numbers
stay numbers, negative ones included, and so does text that is a plain number (`-0.5`).
Must not import FastAPI or the store.
"""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

FORMULA_PREFIXES = ("=", "+", "-", "@", "\t", "\r")
#: Text a spreadsheet reads as a number, not a formula (left as it is).
PLAIN_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def csv_cell(value: Any) -> Any:
    """A value as a CSV cell: None → empty, numbers as they are, text neutralised."""
    if value is None:
        return ""
    if isinstance(value, bool | int | float):
        return value
    text = str(value)
    if text.startswith(FORMULA_PREFIXES) and not PLAIN_NUMBER.match(text):
        return "'" + text
    return text


def csv_text(columns: Sequence[str], rows: Iterable[Mapping[str, Any]]) -> str:
    """CSV with a header of `columns` and one line per row (missing keys empty). Lines end
    in CRLF (RFC 4180): with a bare LF the writer would leave a CR inside a cell unquoted,
    and a reader would take it for the end of a row."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\r\n")
    writer.writerow([csv_cell(c) for c in columns])
    for row in rows:
        writer.writerow([csv_cell(row.get(c)) for c in columns])
    return buffer.getvalue()
