"""Split files: one sample per line, ``folder frame [side]``, and the checks that keep them safe.

The Monodepth2 / AF-SfMLearner format (``splits/endovis/*.txt``): a sequence folder relative to the
data root, an integer frame index and an optional side (``l`` or ``r``, default ``l``), separated
by tabs or spaces. ``test_files.txt`` has no final newline and one line of ``val_files.txt`` uses
spaces, so the parser splits on any whitespace. Blank lines and lines starting with ``#`` are
skipped. Each parsed line remembers its file and line number, so that every later error (a missing
frame, a corrupt image) can name the split line it came from.

A folder may not leave the data root: absolute paths, ``..`` components and backslashes are refused
when the line is parsed. (A symbolic link inside the root is followed; the check is on the text.)
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "SplitLine",
    "check_relative_folder",
    "describe_missing",
    "naming_line",
    "parse_split_lines",
    "read_split_file",
]

_SIDES = ("l", "r")


@dataclass(frozen=True)
class SplitLine:
    """One parsed split line.

    Attributes:
        folder: sequence folder relative to the data root, e.g. ``"dataset1/keyframe3"``.
        frame: frame index as written in the split file (its base depends on the layout).
        side: ``"l"`` or ``"r"``.
        source: the split file it came from (``"<lines>"`` for lines given in code).
        line_number: 1-based line number in `source`.
        text: the line as written, without its newline.

    Examples:
        >>> line = SplitLine("dataset1/keyframe3", 12, "l", "test_files.txt", 4, "dataset1/keyframe3\\t12\\tl")
        >>> line.describe()
        "test_files.txt:4 'dataset1/keyframe3\\\\t12\\\\tl'"
    """

    folder: str
    frame: int
    side: str = "l"
    source: str = "<lines>"
    line_number: int = 0
    text: str = ""

    def describe(self) -> str:
        """``source:line 'text'``, for error messages."""
        text = self.text or f"{self.folder} {self.frame} {self.side}"
        return f"{self.source}:{self.line_number} {text!r}"


def check_relative_folder(folder: str, where: str = "folder") -> str:
    """Return `folder` normalised, or raise `ValueError` if it could leave the data root.

    Refused: empty names, absolute paths (``/x``, ``C:x``), any ``..`` component, backslashes and
    NUL bytes.

    Args:
        folder: a path relative to the data root, ``/``-separated.
        where: what to name in the error (e.g. the split line).

    Examples:
        >>> check_relative_folder("dataset1//keyframe2/")
        'dataset1/keyframe2'
        >>> check_relative_folder("../etc")
        Traceback (most recent call last):
        ...
        ValueError: folder: '../etc' leaves the data root ('..' is not allowed)
    """
    if not folder or "\x00" in folder:
        raise ValueError(f"{where}: expected a folder name, got {folder!r}")
    if "\\" in folder:
        raise ValueError(f"{where}: {folder!r} contains a backslash; use '/' separators")
    if folder.startswith("/") or os.path.isabs(folder) or (len(folder) > 1 and folder[1] == ":"):
        raise ValueError(f"{where}: {folder!r} is an absolute path; split folders are relative to the data root")
    parts = [part for part in folder.split("/") if part not in ("", ".")]
    if ".." in parts:
        raise ValueError(f"{where}: {folder!r} leaves the data root ('..' is not allowed)")
    if not parts:
        raise ValueError(f"{where}: expected a folder name, got {folder!r}")
    return "/".join(parts)


def _parse_line(text: str, source: str, line_number: int) -> SplitLine:
    where = f"{source}:{line_number} {text!r}"
    tokens = text.split()
    if len(tokens) not in (2, 3):
        raise ValueError(f"{where}: expected 'folder frame [side]', got {len(tokens)} fields")
    folder, frame_text = tokens[0], tokens[1]
    side = tokens[2] if len(tokens) == 3 else "l"
    try:
        frame = int(frame_text)
    except ValueError:
        raise ValueError(f"{where}: frame {frame_text!r} is not an integer") from None
    if side not in _SIDES:
        raise ValueError(f"{where}: side {side!r} is not one of {_SIDES}")
    folder = check_relative_folder(folder, where)
    return SplitLine(folder, frame, side, source, line_number, text)


def parse_split_lines(lines: Iterable[str], source: str = "<lines>") -> list[SplitLine]:
    """Parse split lines given as strings (see :func:`read_split_file` for the format).

    Args:
        lines: the lines, with or without their newlines.
        source: the name used in error messages and stored in each :class:`SplitLine`.

    Raises:
        ValueError: for a malformed line, naming `source`, the line number and the line.

    Examples:
        >>> [(s.folder, s.frame, s.side) for s in parse_split_lines(["dataset1/keyframe1 7", "", "seq\\t3\\tr"])]
        [('dataset1/keyframe1', 7, 'l'), ('seq', 3, 'r')]
    """
    parsed = []
    for number, raw in enumerate(lines, start=1):
        text = raw.rstrip("\r\n")
        if not text.strip() or text.lstrip().startswith("#"):
            continue
        parsed.append(_parse_line(text, source, number))
    return parsed


def read_split_file(path: str | os.PathLike) -> list[SplitLine]:
    """Read a split file: ``folder<TAB or spaces>frame[<TAB or spaces>side]`` per line.

    Tabs and spaces both separate fields; a missing final newline, Windows line ends, blank lines
    and ``#`` comments are accepted.

    Args:
        path: the split file, e.g. ``splits/endovis/test_files.txt``.

    Returns:
        The parsed lines, in file order.

    Raises:
        FileNotFoundError: if `path` does not exist.
        ValueError: for a malformed line (wrong field count, a frame that is not an integer, a side
            other than ``l``/``r``, a folder that leaves the data root), naming the file, the line
            number and the line.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     split = Path(tmp) / "test_files.txt"
        ...     _ = split.write_text("dataset1/keyframe3\\t2\\tl\\ndataset2/keyframe4 10 l")  # no final newline
        ...     [(s.folder, s.frame, s.line_number) for s in read_split_file(split)]
        [('dataset1/keyframe3', 2, 1), ('dataset2/keyframe4', 10, 2)]
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"split file {str(path)!r} does not exist")
    text = path.read_text(encoding="utf-8")
    return parse_split_lines(text.splitlines(), source=str(path))


@contextlib.contextmanager
def naming_line(line: SplitLine) -> Iterator[None]:
    """Re-raise file and value errors with the split line appended to the message."""
    try:
        yield
    except FileNotFoundError as err:
        raise FileNotFoundError(f"{err} [split line {line.describe()}]") from err
    except ValueError as err:
        raise ValueError(f"{err} [split line {line.describe()}]") from err


def describe_missing(path: Path) -> str:
    """ "file ... not found", naming the deepest folder on its way that exists and what it lacks."""
    folder = path.parent
    while folder != folder.parent and not folder.exists():
        folder = folder.parent
    if folder == path.parent:
        return f"file {str(path)!r} not found"
    return f"file {str(path)!r} not found ({str(folder)!r} has no {path.relative_to(folder).parts[0]!r})"
