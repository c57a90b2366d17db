"""Reading mission files: YAML in, a validated :class:`Mission` out, or a
:class:`MissionError` listing every problem as ``file:line: field: message``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from fcs_companion.errors import MissionError
from fcs_companion.mission.model import Mission

__all__ = ["load_mission", "parse_mission"]


def _line_of(node: yaml.Node | None, loc: tuple[int | str, ...]) -> int | None:
    """1-based line of the YAML node at a pydantic error location, or of its nearest parent."""
    line = node.start_mark.line + 1 if node is not None else None
    for key in loc:
        if isinstance(node, yaml.MappingNode):
            nxt = next((v for k, v in node.value if getattr(k, "value", None) == key), None)
        elif isinstance(node, yaml.SequenceNode) and isinstance(key, int) and 0 <= key < len(node.value):
            nxt = node.value[key]
        else:
            nxt = None
        if nxt is None:
            break
        node = nxt
        line = node.start_mark.line + 1
    return line


def _format(source: str, line: int | None, loc: tuple[int | str, ...], msg: str) -> str:
    path = ".".join(str(p) for p in loc) or "(top level)"
    return f"{source}:{line if line is not None else '?'}: {path}: {msg}"


def parse_mission(text: str, source: str = "<string>") -> Mission:
    """Validate mission YAML text; raise MissionError with one line per problem."""
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
        data: Any = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        problem = getattr(exc, "problem", None) or str(exc)
        raise MissionError([_format(source, line, (), f"not valid YAML: {problem}")]) from None
    if not isinstance(data, dict):
        raise MissionError([_format(source, 1, (), "a mission file must be a YAML mapping "
                                                   f"(got {type(data).__name__})")])
    try:
        return Mission.model_validate(data)
    except ValidationError as exc:
        problems = []
        for err in exc.errors(include_url=False):
            loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith("function-")))
            msg = err["msg"].removeprefix("Value error, ")
            if err["type"] == "extra_forbidden":
                msg = "unknown field (check spelling; see docs/mission-format.md)"
            problems.append(_format(source, _line_of(root, loc), loc, msg))
        raise MissionError(problems) from None


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MissionError([f"{p}: cannot read: {exc}"]) from None
    return parse_mission(text, str(p))
