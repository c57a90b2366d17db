"""Command-line pieces shared by ``fcs-companion``, ``fcs-mission`` and ``fcs-sitl``.

Value types for ``argparse`` (``type=``) that check an option before any work
starts, so a bad value is a one-line usage error with exit code 2; the help
formatter that shows every default; ``--version``, ``-v`` and ``-o/--out``
added the same way everywhere.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import textwrap
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn, TextIO

from fcs_companion import __version__

__all__ = [
    "STDOUT",
    "HelpFormatter",
    "OneLineParser",
    "Parser",
    "add_json",
    "add_out",
    "add_verbose",
    "add_version",
    "finite_float",
    "fraction",
    "int_in",
    "json_target",
    "nonneg_float",
    "nonneg_int",
    "out_dir",
    "out_file",
    "positive_float",
    "positive_float_list",
    "positive_int",
    "positive_int_list",
    "report_stream",
    "seed",
]

STDOUT = "-"
"""The file name that means standard output (``--json -``)."""


class HelpFormatter(argparse.HelpFormatter):
    """Help that ends every option with its default, unless the text already says it.

    Options without a value to show (default None, flags that are off) say what
    happens without them in their own text, as ``(default: the mission's)``.
    Descriptions and epilogs keep their line breaks; a long line wraps under
    its own indentation, or for a ``NAME  text`` line (a glossary entry) under
    the text.
    """

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        out = []
        for line in text.splitlines():
            body = line.strip()
            lead = indent + line[:len(line) - len(line.lstrip())]
            gap = re.search(r"\S  +(?=\S)", body)
            hang = lead + " " * (gap.end() if gap else 0)
            out.append(textwrap.fill(body, width, initial_indent=lead, subsequent_indent=hang,
                                     replace_whitespace=False, drop_whitespace=True) if body else "")
        return "\n".join(out)

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if ("default" in text or not action.option_strings or default is None or default is False
                or default is argparse.SUPPRESS or action.nargs == 0):
            return text
        shown = ",".join(map(str, default)) if isinstance(default, (list, tuple)) else default
        return f"{text} (default: {str(shown).replace('%', '%%')})"


class Parser(argparse.ArgumentParser):
    """argparse with :class:`HelpFormatter` (a bad option: usage, error line, exit 2)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


class OneLineParser(Parser):
    """A :class:`Parser` that reports a bad option as one line, without the usage block (a daemon's
    log keeps one line per event)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def add_version(parser: argparse.ArgumentParser, prog: str) -> None:
    """``--version``: the installed package's version."""
    parser.add_argument("--version", action="version", version=f"{prog} {__version__}",
                        help="print the version and exit")


def add_verbose(parser: argparse.ArgumentParser, *, in_subcommand: bool = False) -> None:
    """``-v/--verbose``. In a subcommand its default is left unset, so ``-v`` before the
    subcommand is not overwritten by the subcommand's own default."""
    parser.add_argument("-v", "--verbose", action="store_true",
                        default=argparse.SUPPRESS if in_subcommand else False, help="debug logging")


def add_out(parser: argparse.ArgumentParser, help: str, *, metavar: str, type: Callable[[str], Any],
            required: bool = False, aliases: Sequence[str] = (), default: Any = None) -> None:
    """``-o/--out``, the one output option of every command; ``aliases`` (older names of the
    same option) keep working but are not shown in the help."""
    group = parser.add_mutually_exclusive_group(required=required)
    group.add_argument("-o", "--out", metavar=metavar, type=type, help=help, default=default)
    for alias in aliases:
        group.add_argument(alias, dest="out", metavar=metavar, type=type, help=argparse.SUPPRESS)


def add_json(parser: argparse.ArgumentParser, what: str) -> None:
    """``--json FILE``: ``what`` as JSON, to a file or (``-``) to standard output."""
    parser.add_argument("--json", type=json_target, metavar="FILE",
                        help=f"also write {what} as JSON to FILE; - for standard output, with the "
                             f"printed report moved to standard error (default: none)")


def report_stream(json_target: str | None) -> TextIO:
    """Where a command prints its report (tables, notes): stderr when ``--json -`` takes stdout."""
    return sys.stderr if json_target == STDOUT else sys.stdout


# -- value types ----------------------------------------------------------------------------------

def _number(text: str, kind: type[int] | type[float], ok: Callable[[float], bool], allowed: str) -> Any:
    try:
        v = kind(text)
    except ValueError:
        what = "a whole number" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
    if not (math.isfinite(v) and ok(v)):
        raise argparse.ArgumentTypeError(f"{text} is not {allowed}")
    return v


def int_in(low: int, high: int) -> Callable[[str], int]:
    """A whole number in ``low..high``."""
    def parse(text: str) -> int:
        return int(_number(text, int, lambda v: low <= v <= high, f"in {low}..{high}"))

    parse.__name__ = f"int_in_{low}_{high}"
    return parse


def positive_int(text: str) -> int:
    """A whole number >= 1."""
    return int(_number(text, int, lambda v: v >= 1, "a whole number >= 1"))


def nonneg_int(text: str) -> int:
    """A whole number >= 0."""
    return int(_number(text, int, lambda v: v >= 0, "a whole number >= 0"))


def seed(text: str) -> int:
    """A random seed: a whole number >= 0 (what numpy's generators take)."""
    return int(_number(text, int, lambda v: v >= 0, "a valid seed (a whole number >= 0)"))


def positive_float(text: str) -> float:
    """A finite number > 0."""
    return float(_number(text, float, lambda v: v > 0, "a positive number"))


def nonneg_float(text: str) -> float:
    """A finite number >= 0."""
    return float(_number(text, float, lambda v: v >= 0, "a number >= 0"))


def finite_float(text: str) -> float:
    """Any finite number."""
    return float(_number(text, float, lambda v: True, "a finite number"))


def fraction(text: str) -> float:
    """A probability or fraction in 0..1."""
    return float(_number(text, float, lambda v: 0 <= v <= 1, "in 0..1"))


def positive_int_list(text: str) -> list[int]:
    """Comma-separated whole numbers >= 1, at least one."""
    parts = [s.strip() for s in text.split(",") if s.strip()]
    if not parts:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of whole numbers")
    return [positive_int(s) for s in parts]


def positive_float_list(text: str) -> list[float]:
    """Comma-separated finite numbers > 0, at least one."""
    parts = [s.strip() for s in text.split(",") if s.strip()]
    if not parts:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of numbers")
    return [positive_float(s) for s in parts]


def out_dir(text: str) -> str:
    """An output directory: absent (it is created) or an existing directory, never a file."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is an existing file, not a directory")
    _check_parents(text, path)
    return text


def out_file(text: str) -> str:
    """An output file: absent or an existing file (overwritten), never a directory."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a directory, not a file")
    _check_parents(text, path)
    return text


def json_target(text: str) -> str:
    """Where a JSON result goes: a file (see :func:`out_file`) or ``-`` for standard output."""
    return STDOUT if text == STDOUT else out_file(text)


def _check_parents(text: str, path: Path) -> None:
    """Every existing ancestor must be a directory, or the file cannot be created there."""
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise argparse.ArgumentTypeError(f"{text}: {parent} is a file, not a directory")
            return
