"""Collecting validation problems with the JSON path of each (``objects[3].ellipsoid.axes[1]``)."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


class DocumentError(ValueError):
    """A document (scene map, dataset, annotations) failed validation.

    Attributes:
        problems: ``(path, message)`` pairs, in document order.
    """

    def __init__(self, what: str, problems: list[tuple[str, str]]) -> None:
        self.problems = problems
        shown = problems[:MAX_SHOWN_PROBLEMS]
        lines = "\n".join(f"  {p or '<root>'}: {m}" for p, m in shown)
        more = len(problems) - len(shown)
        if more:
            lines += f"\n  ... and {more} more (fix these first)"
        super().__init__(f"invalid {what} ({len(problems)} problem(s)):\n{lines}")


#: A document error prints at most this many problems (a file of 200 000 bad boxes would
#: print megabytes); all of them stay in ``problems``.
MAX_SHOWN_PROBLEMS = 20


def read_json(path: str | Path) -> Any:
    """A JSON file's document, or ValueError naming the file and what is wrong with it.

    Deeply nested JSON (Python's parser recurses) is refused as such, never a traceback.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc
    except RecursionError as exc:
        raise ValueError(f"{path}: JSON nested too deeply to be a reloc document") from exc


#: The largest integer a JSON number holds exactly everywhere (JavaScript's Number).
MAX_SAFE_INTEGER = 2**53 - 1


class Checker:
    """Walks a JSON document, recording problems instead of stopping at the first."""

    def __init__(self) -> None:
        self.problems: list[tuple[str, str]] = []
        self._path: list[str] = []

    @property
    def path(self) -> str:
        """The current JSON path."""
        out = ""
        for part in self._path:
            out += part if part.startswith("[") or not out else f".{part}"
        return out

    @contextmanager
    def at(self, key: str | int) -> Iterator[None]:
        """Descend into ``key`` (a field name or a list index) for the ``with`` block."""
        self._path.append(f"[{key}]" if isinstance(key, int) else key)
        try:
            yield
        finally:
            self._path.pop()

    def fail(self, message: str) -> None:
        """Record a problem at the current path."""
        self.problems.append((self.path, message))

    def field(self, obj: dict[str, Any], key: str, required: bool = True) -> Any:
        """``obj[key]``, recording a problem when it is missing and required."""
        if key not in obj:
            if required:
                with self.at(key):
                    self.fail("is required")
            return None
        return obj[key]

    def number(self, value: Any, *, positive: bool = False) -> float | None:
        """A finite number (bools are not numbers), or None after recording why not."""
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail("must be a number")
            return None
        if not math.isfinite(value):
            self.fail("must be finite")
            return None
        if positive and value <= 0:
            self.fail("must be > 0")
            return None
        return float(value)

    def integer(self, value: Any, *, positive: bool = False) -> int | None:
        """An integer (bools are not) that JSON clients can hold, or None after recording why.

        Within ±(2^53 - 1), the integers every JSON reader (JavaScript's included) keeps
        exact and that fit the int64 fields of the gRPC messages.
        """
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail("must be an integer")
            return None
        if abs(value) > MAX_SAFE_INTEGER:
            self.fail(f"must be within ±{MAX_SAFE_INTEGER} (2^53 - 1)")
            return None
        if positive and value <= 0:
            self.fail("must be > 0")
            return None
        return value

    def vector(self, value: Any, n: int, *, positive: bool = False) -> list[float] | None:
        """A list of ``n`` finite numbers; each bad entry is reported at its own index."""
        if not isinstance(value, list) or len(value) != n:
            self.fail(f"must be a list of {n} numbers")
            return None
        out = []
        for i, v in enumerate(value):
            with self.at(i):
                out.append(self.number(v, positive=positive))
        return None if any(v is None for v in out) else [float(v) for v in out if v is not None]

    def matrix(self, value: Any, rows: int, cols: int) -> list[list[float]] | None:
        """A ``rows × cols`` nested list of finite numbers."""
        if not isinstance(value, list) or len(value) != rows:
            self.fail(f"must be a {rows}x{cols} matrix (list of rows)")
            return None
        out = []
        for i, row in enumerate(value):
            with self.at(i):
                out.append(self.vector(row, cols))
        return None if any(r is None for r in out) else [r for r in out if r is not None]

    def raise_if_any(self, what: str) -> None:
        """Raise :class:`DocumentError` if problems were recorded."""
        if self.problems:
            raise DocumentError(what, self.problems)
