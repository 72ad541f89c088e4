"""Reading TOML with messages that name the file, the line and, for typos, the likely key.

Every failure is a one-line ``ValueError``: keys, values and paths that could break the line
(newlines, control characters) or flood it are shown by :func:`show`.
"""

from __future__ import annotations

import difflib
import math
import pathlib
import re
import tomllib

SHOWN = 60  # characters of a value quoted in a message: enough for any sane key, path or number


def show(value, limit=SHOWN):
    """``repr`` of a value for a one-line message, cut to ``limit`` characters."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def show_path(path):
    """A path as typed when it is printable, else its escaped repr (no newline in a message)."""
    text = str(path)
    return text if text.isprintable() else repr(text)


MAX_BYTES = 64 * 2**20  # a data file or campaign larger than this is refused before it is read


def read_text(path):
    """The text of ``path`` (UTF-8, optional byte-order mark); ValueError naming the file.

    A file larger than MAX_BYTES (a digitised curve is kilobytes; 10^6 rows are about 25 MB) is
    refused from its size alone, before anything is read."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"{show_path(path)}: file not found")
    try:
        size = path.stat().st_size
        if size > MAX_BYTES:
            raise ValueError(f"{show_path(path)}: {size / 2**20:.0f} MiB is more than a data "
                             f"file may hold ({MAX_BYTES // 2**20} MiB): thin or split it")
        raw = path.read_bytes()
    except OSError as err:
        raise ValueError(f"{show_path(path)}: cannot read: {err.strerror}") from None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = raw[:err.start].count(b"\n") + 1
        raise ValueError(f"{show_path(path)}:{line}: not UTF-8 text (byte {raw[err.start]:#04x} at "
                         f"offset {err.start}); save the file as UTF-8") from None


def finite_number(value):
    """float(value) for a TOML int or float that is finite, else None (bools are not numbers)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        v = float(value)
    except OverflowError:  # a TOML integer beyond the float range
        return None
    return v if math.isfinite(v) else None


class Located:
    """A parsed TOML file that can say on which line a key or table appears."""

    def __init__(self, path):
        self.path = pathlib.Path(path)
        self.text = read_text(self.path)
        try:
            self.data = tomllib.loads(self.text)
        except tomllib.TOMLDecodeError as err:
            message = " ".join(str(err).split())
            found = re.search(r"at line (\d+)", message)
            where = f"{self.name}:{found.group(1)}" if found else self.name
            raise ValueError(f"{where}: not valid TOML: {message}") from None
        self.lines = self.text.split("\n")  # numbered as tomllib numbers them

    @property
    def name(self):
        return show_path(self.path)

    def line_of(self, key, after=0):
        """1-based line of ``key =``, ``[key]``, ``[a.key]`` or ``{..., key = ``; None if absent."""
        k = re.escape(key)
        pattern = re.compile(rf"^\s*(\[+\s*(?:[^\]]*[.\s])?{k}\s*\]+|{k}\s*[=.]|.*[{{,]\s*{k}\s*=)")
        for i, line in enumerate(self.lines[after:], start=after + 1):
            if pattern.match(line):
                return i
        return None

    def where(self, key, after=0):
        line = self.line_of(key, after)
        return f"{self.name}:{line}" if line else self.name

    def fail(self, key, message, after=0):
        raise ValueError(f"{self.where(key, after)}: {message}")

    def table(self, doc, key, context, after=0):
        """``doc[key]`` when it is a table (``{}`` when absent); fails for any other value."""
        value = doc.get(key, {})
        if not isinstance(value, dict):
            self.fail(key, f"'{key}' in {context} must be a table [{key}], found {show(value)}",
                      after)
        return value

    def check_keys(self, table, allowed, context, after=0):
        for key in table:
            if key not in allowed:
                hint = difflib.get_close_matches(key, allowed, n=1)
                extra = (f"; did you mean '{hint[0]}'?" if hint
                         else f"; allowed: {', '.join(allowed)}")
                self.fail(key, f"unknown key {show(key)} in {context}{extra}", after)

    def number(self, table, key, context, low=-math.inf, high=math.inf, required=True,
               default=None, low_open=False, high_open=False, after=0):
        if key not in table:
            if required:  # at the table's line: "[[interface]]" -> interface, "parameter nu" -> nu
                self.fail(context.strip("[]").split()[-1], f"{context} needs '{key}'", after)
            return default
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(key, f"{key} = {show(value)} in {context} must be a number", after)
        v = finite_number(value)
        bad_low = v is not None and (v <= low if low_open else v < low)
        bad_high = v is not None and (v >= high if high_open else v > high)
        if v is None or bad_low or bad_high:
            shown = f"{value:g}" if isinstance(value, float) else show(value)
            lo = "(" if low_open else "["
            hi = ")" if high_open else "]"
            self.fail(key, f"{key} = {shown} in {context} is out of range; valid range "
                      f"{lo}{low:g}, {high:g}{hi}", after)
        return v
