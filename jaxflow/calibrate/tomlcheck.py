"""Reading TOML with messages that name the file, the line and, for typos, the likely key."""

from __future__ import annotations

import difflib
import math
import pathlib
import re
import tomllib


class Located:
    """A parsed TOML file that can say on which line a key or table appears."""

    def __init__(self, path):
        self.path = pathlib.Path(path)
        if not self.path.is_file():
            raise ValueError(f"{self.path}: file not found")
        self.text = self.path.read_text()
        try:
            self.data = tomllib.loads(self.text)
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"{self.path}: not valid TOML: {err}") from None
        self.lines = self.text.splitlines()

    def line_of(self, key, after=0):
        pattern = re.compile(rf"^\s*(\[+\s*{re.escape(key)}\s*\]+|{re.escape(key)}\s*=|.*[{{,]\s*"
                             rf"{re.escape(key)}\s*=)")
        for i, line in enumerate(self.lines[after:], start=after + 1):
            if pattern.match(line):
                return i
        return None

    def where(self, key, after=0):
        line = self.line_of(key, after)
        return f"{self.path}:{line}" if line else str(self.path)

    def fail(self, key, message, after=0):
        raise ValueError(f"{self.where(key, after)}: {message}")

    def check_keys(self, table, allowed, context, after=0):
        for key in table:
            if key not in allowed:
                hint = difflib.get_close_matches(key, allowed, n=1)
                extra = (f"; did you mean '{hint[0]}'?" if hint
                         else f"; allowed: {', '.join(allowed)}")
                self.fail(key, f"unknown key '{key}' in {context}{extra}", after)

    def number(self, table, key, context, low=-math.inf, high=math.inf, required=True,
               default=None, low_open=False, after=0):
        if key not in table:
            if required:
                self.fail(context, f"{context} needs '{key}'", after)
            return default
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(key, f"{key} = {value!r} in {context} must be a number", after)
        value = float(value)
        bad_low = value <= low if low_open else value < low
        if not math.isfinite(value) or bad_low or value > high:
            lo = "(" if low_open else "["
            self.fail(key, f"{key} = {value:g} in {context} is out of range; valid range "
                      f"{lo}{low:g}, {high:g}]", after)
        return value
