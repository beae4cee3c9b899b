"""Reading a TOML file a user typed (a world file, a noise file): bounded, one error type.

A leaf module: world files and noise files are read the same way, so a file that is too
large, not UTF-8, not TOML or nested too deeply gets the same one-line error from both.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from navlearn.validate import regular_file

MAX_TOML_BYTES = 1 << 20  # a world or noise file; the built-in worlds are under 1 kB


def read_toml(path: Path, error: type[Exception], what: str) -> dict[str, Any]:
    """The parsed TOML of ``path``; any problem is ``error("PATH: problem")``."""
    regular_file(path, what, error)
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_TOML_BYTES + 1)
        if len(raw) > MAX_TOML_BYTES:
            raise error(f"{path}: over {MAX_TOML_BYTES} bytes; not a {what}")
        text = raw.decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read: {exc}") from None
    return parse_toml(text, str(path), error)


def parse_toml(text: str, source: str, error: type[Exception]) -> dict[str, Any]:
    """``tomllib.loads`` with its failures as ``error("SOURCE: syntax: ...")``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{source}: syntax: {exc}") from None
    except RecursionError:  # tomllib recurses once per level of nesting
        raise error(f"{source}: syntax: nested too deeply") from None
