"""Reading the files a user gives the program (config, vehicle, scenario, OUQ problem): limits and clear errors.

Every failure is a :class:`UserFileError` (a ``ValueError``) with one line saying what is
wrong with the file, never a traceback: a missing path, a directory, a FIFO or device
(refused up front: reading one could block forever), a file above :data:`MAX_FILE_BYTES`,
bytes that are not UTF-8, a syntax error, a number too long to convert, or a document
nested more than :data:`MAX_DEPTH` tables / arrays deep.  Callers re-raise it as their own
error type (``ConfigError``, ``VehicleError``, ``ProblemError``, ``ScenarioError``) so the
message names the file.
"""
from __future__ import annotations

import json
import os
import stat
import tomllib
from pathlib import Path
from typing import Any

#: Largest user file read [bytes]; the shipped configs, vehicles and problems are a few kB.
MAX_FILE_BYTES = 4 * 1024 * 1024
#: Deepest nesting of tables / arrays accepted (the shipped files use at most 3).
MAX_DEPTH = 16


class UserFileError(ValueError):
    """A user file cannot be read or parsed; the message says why (without the path)."""


def check_regular_file(path: str | os.PathLike, *, max_bytes: int | None = MAX_FILE_BYTES) -> Path:
    """``path`` as a Path if it is an existing regular file of at most ``max_bytes``, else UserFileError.

    A FIFO, socket or device is refused before it is opened: ``open`` or ``read`` on one can block forever.
    """
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise UserFileError(f"cannot read: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise UserFileError("is a directory, not a file")
    if not stat.S_ISREG(st.st_mode):
        raise UserFileError("not a regular file (a FIFO, socket or device); give a file")
    if max_bytes is not None and st.st_size > max_bytes:
        raise UserFileError(f"{st.st_size} bytes is more than the {max_bytes} a file of this kind may have")
    return p


def read_text(path: str | os.PathLike, *, max_bytes: int = MAX_FILE_BYTES) -> str:
    """The UTF-8 text of a regular file (a leading byte-order mark is dropped)."""
    p = check_regular_file(path, max_bytes=max_bytes)
    try:
        with p.open("rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as exc:
        raise UserFileError(f"cannot read: {exc.strerror or exc}") from None
    if len(data) > max_bytes:
        raise UserFileError(f"more than the {max_bytes} bytes a file of this kind may have")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise UserFileError(f"not UTF-8 text (byte {exc.start}: {data[exc.start:exc.start + 1]!r})") from None


def _depth_error(doc: Any) -> str | None:
    """None when ``doc`` is nested at most MAX_DEPTH deep, else the message (iterative: no recursion)."""
    stack = [(doc, 0)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, dict):
            children = node.values()
        elif isinstance(node, list):
            children = node
        else:
            continue
        if depth >= MAX_DEPTH:
            return f"nested more than {MAX_DEPTH} tables or arrays deep"
        stack.extend((c, depth + 1) for c in children)
    return None


def parse_document(text: str, fmt: str = "toml") -> Any:
    """Parse TOML (``fmt="toml"``) or JSON text; UserFileError on any syntax, size or nesting problem."""
    label = fmt.upper()
    try:
        doc = json.loads(text) if fmt == "json" else tomllib.loads(text)
    except RecursionError:
        raise UserFileError(f"not valid {label}: nested too deeply (at most {MAX_DEPTH} levels)") from None
    except ValueError as exc:  # TOMLDecodeError, JSONDecodeError, an integer of more than 4300 digits
        raise UserFileError(f"not valid {label}: {exc}") from None
    why = _depth_error(doc)
    if why:
        raise UserFileError(why)
    return doc


def load_document(path: str | os.PathLike, fmt: str | None = None) -> Any:
    """Read and parse a user's TOML or JSON file (``fmt`` None: JSON for ``.json``, else TOML)."""
    if fmt is None:
        fmt = "json" if Path(path).suffix.lower() == ".json" else "toml"
    return parse_document(read_text(path), fmt)
