"""Reading mission files: YAML in, a validated :class:`Mission` out, or a
:class:`MissionError` listing every problem as ``file:line: field.path: message``.

The YAML is composed into a node tree first so every problem can be traced to
its line. The loader is stricter than plain ``yaml.safe_load``: a key given
twice in one mapping is an error (YAML itself would silently keep the last),
and so is a document larger than the limits of :mod:`fcs_companion.mission.limits`
(file bytes, YAML nodes, items of one list), refused while it is read, before
a large tree exists. Numbers follow YAML 1.2 as editors do: ``1e-3`` is a
number (plain YAML 1.1 reads it as text).
"""

from __future__ import annotations

import re
import types
import typing
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from fcs_companion.errors import MissionError, ParameterError
from fcs_companion.geodesy import LocalFrame
from fcs_companion.mission.limits import (
    MAX_FILE_BYTES,
    MAX_MISSION_TRIGGER_POINTS,
    MAX_YAML_ITEMS,
    MAX_YAML_NODES,
)
from fcs_companion.mission.model import FieldProblem, GuidePathSpec, Mission

__all__ = ["compose_yaml", "format_problem", "line_of", "load_mission", "parse_mission"]

Loc = tuple[int | str, ...]


class _TooLargeError(Exception):
    """A document past a size limit, found while it is read."""

    def __init__(self, line: int, loc: Loc, message: str) -> None:
        super().__init__(message)
        self.line, self.loc, self.message = line, loc, message


class _Loader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that stops at :data:`MAX_YAML_NODES` nodes or :data:`MAX_YAML_ITEMS`
    items in one list or mapping, as it composes, so an oversized document never becomes a tree."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._nodes = 0
        self._path: list[int | str] = []

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node | None:
        if parent is not None and len(parent.value) >= MAX_YAML_ITEMS:
            kind = "list" if isinstance(parent, yaml.SequenceNode) else "mapping"
            raise _TooLargeError(parent.start_mark.line + 1, tuple(self._path),
                                 f"a {kind} of more than {MAX_YAML_ITEMS} items; the longest list a "
                                 f"mission holds, a guide path's vertices, has at most {MAX_YAML_ITEMS}")
        self._nodes += 1
        if self._nodes > MAX_YAML_NODES:
            raise _TooLargeError(self.peek_event().start_mark.line + 1, (),
                                 f"the document has more than {MAX_YAML_NODES} YAML nodes; a mission file "
                                 f"holds at most {MAX_YAML_NODES}")
        key = index.value if isinstance(index, yaml.ScalarNode) else index
        if key is not None:
            self._path.append(key)
        try:
            return super().compose_node(parent, index)
        finally:
            if key is not None:
                self._path.pop()


# YAML 1.2 floats that YAML 1.1 reads as text: no dot (1e-3) or an unsigned exponent (1.5e3).
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."))


def line_of(node: yaml.Node | None, loc: Loc) -> int | None:
    """1-based line of the YAML node at a pydantic error location, or of its nearest parent."""
    line = node.start_mark.line + 1 if node is not None else None
    for key in loc:
        if isinstance(node, yaml.MappingNode):
            nxt = next((v for k, v in node.value if getattr(k, "value", None) == str(key)), None)
        elif isinstance(node, yaml.SequenceNode) and isinstance(key, int) and 0 <= key < len(node.value):
            nxt = node.value[key]
        else:
            nxt = None
        if nxt is None:
            break
        node = nxt
        line = node.start_mark.line + 1
    return line


def format_problem(source: str, line: int | None, loc: Loc, msg: str) -> str:
    """One problem line, ``file:line: field.path: message`` (also used for experiment files)."""
    path = ".".join(str(p) for p in loc) or "(top level)"
    return f"{source}:{line if line is not None else '?'}: {path}: {msg}"


def _duplicate_keys(node: yaml.Node, source: str) -> list[str]:
    """One problem per key repeated within a mapping (merge keys ``<<`` excepted)."""
    problems: list[tuple[int, str]] = []
    stack: list[tuple[yaml.Node, Loc]] = [(node, ())]
    visited: set[int] = set()
    while stack:
        n, loc = stack.pop()
        if id(n) in visited:
            continue
        visited.add(id(n))
        if isinstance(n, yaml.MappingNode):
            first: dict[str, int] = {}
            for k, v in n.value:
                if isinstance(k, yaml.ScalarNode) and k.tag != "tag:yaml.org,2002:merge":
                    line = k.start_mark.line + 1
                    if k.value in first:
                        problems.append((line, format_problem(source, line, (*loc, k.value),
                                                       f"duplicate key {k.value!r} (first given at line "
                                                       f"{first[k.value]}); give each key once")))
                    else:
                        first[k.value] = line
                stack.append((v, (*loc, getattr(k, "value", "?"))))
        elif isinstance(n, yaml.SequenceNode):
            stack.extend((v, (*loc, i)) for i, v in enumerate(n.value))
    return [p for _, p in sorted(problems)]


def _expanded_size(node: yaml.Node, memo: dict[int, int]) -> int:
    """Node count with aliases expanded, computed without expanding them."""
    if id(node) in memo:
        return memo[id(node)]
    memo[id(node)] = 1  # a cycle counts once; the constructor handles recursion
    if isinstance(node, yaml.MappingNode):
        size = 1 + sum(_expanded_size(k, memo) + _expanded_size(v, memo) for k, v in node.value)
    elif isinstance(node, yaml.SequenceNode):
        size = 1 + sum(_expanded_size(v, memo) for v in node.value)
    else:
        size = 1
    memo[id(node)] = size
    return size


def _yaml_problem(exc: yaml.YAMLError, source: str, text: str) -> str:
    mark = getattr(exc, "problem_mark", None)
    if mark is not None:
        problem = getattr(exc, "problem", None) or str(exc)
        context = getattr(exc, "context", None)
        where = f" ({context})" if context and "while" not in context else ""
        return format_problem(source, mark.line + 1, (), f"not valid YAML: {problem}{where}")
    if isinstance(exc, yaml.reader.ReaderError):
        line = text[: exc.position].count("\n") + 1
        return format_problem(source, line, (),
                              f"not a text file: unacceptable character #x{exc.character:04x} "
                              f"at offset {exc.position}; a mission file is UTF-8 YAML text")
    return format_problem(source, None, (), f"not valid YAML: {exc}")


def compose_yaml(text: str, source: str) -> tuple[yaml.Node | None, Any]:
    """Parse YAML safely into (node tree for line numbers, plain data); MissionError on bad
    YAML, duplicate keys, too many nodes or list items, or alias bombs. Also used for experiment
    files."""
    try:
        loader = _Loader(text)
    except yaml.YAMLError as exc:
        raise MissionError([_yaml_problem(exc, source, text)]) from None
    try:
        root = loader.get_single_node()
        if root is None:
            return None, None
        dup = _duplicate_keys(root, source)
        if dup:
            raise MissionError(dup)
        if _expanded_size(root, {}) > MAX_YAML_NODES:
            raise MissionError([format_problem(
                source, 1, (), f"the document expands to more than {MAX_YAML_NODES} "
                               f"YAML nodes through aliases; write it out plainly")])
        return root, loader.construct_document(root)
    except _TooLargeError as exc:
        raise MissionError([format_problem(source, exc.line, exc.loc, exc.message)]) from None
    except yaml.YAMLError as exc:
        raise MissionError([_yaml_problem(exc, source, text)]) from None
    except RecursionError:
        raise MissionError([format_problem(source, 1, (), "nested too deeply to be a mission file")]) \
            from None
    finally:
        loader.dispose()


def _unwrap(tp: Any) -> list[Any]:
    """The member types of an annotation (through Annotated, Optional and unions)."""
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        return _unwrap(typing.get_args(tp)[0])
    if origin in (typing.Union, types.UnionType):
        return [m for a in typing.get_args(tp) for m in _unwrap(a)]
    return [tp]


def _types_at(loc: Loc) -> list[Any]:
    """The annotation(s) of the field at ``loc``, walking the model classes from Mission."""
    current: list[Any] = [Mission]
    for key in loc:
        nxt: list[Any] = []
        for tp in (m for c in current for m in _unwrap(c)):
            if isinstance(tp, type) and issubclass(tp, BaseModel) and isinstance(key, str):
                if key in tp.model_fields:
                    nxt.append(tp.model_fields[key].annotation)
            elif isinstance(key, int) and typing.get_origin(tp) is list:
                nxt.append(typing.get_args(tp)[0])
        current = nxt
    return current


def _allowed_keys(loc: Loc) -> list[str] | None:
    """Field names of the model that holds the mapping at ``loc`` (None if not a model)."""
    models = [m for c in _types_at(loc) for m in _unwrap(c)
              if isinstance(m, type) and issubclass(m, BaseModel)]
    return list(models[0].model_fields) if models else None


def _description(loc: Loc) -> str | None:
    """The model's description of the field at ``loc``."""
    if not loc or not isinstance(loc[-1], str):
        return None
    models = [m for c in _types_at(loc[:-1]) for m in _unwrap(c)
              if isinstance(m, type) and issubclass(m, BaseModel) and loc[-1] in m.model_fields]
    return models[0].model_fields[str(loc[-1])].description if models else None


def _message(err: Any, loc: Loc) -> str:
    """A pydantic error phrased as what is wrong and what is allowed."""
    kind = err["type"]
    msg = str(err["msg"]).removeprefix("Value error, ")
    value = err.get("input")
    if kind == "extra_forbidden":
        allowed = _allowed_keys(loc[:-1])
        hint = f"allowed here: {', '.join(allowed)}" if allowed else "see docs/mission-format.md"
        return f"unknown field {str(loc[-1])!r}; {hint}"
    if kind == "invalid_key":
        return f"keys must be strings (got {value!r}); quote it"
    if kind == "missing":
        if isinstance(loc[-1], int):
            return f"too few items: item {loc[-1]} is missing; expected a pair such as [north_m, east_m]"
        desc = _description(loc)
        return f"required field is missing ({desc})" if desc else "required field is missing"
    if kind == "finite_number":
        return f"{msg} (got {value!r}); NaN and infinity are not allowed"
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 1e300:
        return f"{msg} (got a number with {len(str(abs(value)))} digits, too large)"
    if kind == "string_pattern_mismatch":
        return f"names are 1-64 letters, digits, '_', '.' or '-' (got {value!r})"
    if kind == "literal_error" and loc == ("version",):
        return f"unsupported format version {value!r}; this program reads version 1"
    if isinstance(value, (str, int, float, bool)) or value is None:
        text = repr(value)
        if len(text) > 40:
            text = text[:37] + "..."
        if "got" not in msg:
            return f"{msg} (got {text})"
    return msg


def parse_mission(text: str, source: str = "<string>") -> Mission:
    """Validate mission YAML text; raise MissionError with one line per problem."""
    root, data = compose_yaml(text, source)
    if root is None:
        raise MissionError([format_problem(source, 1, (), "the file is empty; a mission file is a YAML "
                                                          "mapping with at least name, origin, guide_paths "
                                                          "and formations")])
    if not isinstance(data, dict):
        kinds: dict[type, str] = {list: "a list", str: "a single string", int: "a single number",
                                  float: "a single number", bool: "a single true/false"}
        kind = kinds.get(type(data), f"a single {type(data).__name__}")
        raise MissionError([format_problem(source, root.start_mark.line + 1, (),
                                    f"a mission file must be a YAML mapping of fields (name, origin, "
                                    f"guide_paths, formations, ...), got {kind}")])
    try:
        mission = Mission.model_validate(data, context={"defer_references": True})
    except ValidationError as exc:
        problems = []
        for err in exc.errors(include_url=False):
            loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith("function-")))
            problems.append(format_problem(source, line_of(root, loc), loc, _message(err, loc)))
        raise MissionError(problems) from None
    refs = mission.reference_problems() or _geometry_problems(mission)
    if refs:
        raise MissionError([format_problem(source, line_of(root, loc), loc, msg) for loc, msg in refs])
    return mission


def _geometry_problems(mission: Mission) -> list[FieldProblem]:
    """Problems only visible once the guide paths are built: sizes (vertices far from the origin,
    too long, too many trigger points; checked before any point is made) and trigger indices."""
    from fcs_companion.mission.resolve import build_path  # resolve imports the model only

    problems: list[FieldProblem] = []
    o = mission.origin
    frame = LocalFrame(o.lat_deg, o.lon_deg, o.alt_m)
    counts: dict[str, int] = {}
    for k, spec in enumerate(mission.guide_paths):
        try:
            counts[spec.name] = build_path(spec, frame).n_points
        except ParameterError as exc:
            if exc.name in GuidePathSpec.model_fields:  # a limit of the mission format
                problems.append((("guide_paths", k, exc.name), exc.allowed))
                continue
            field = "points_ne_m" if spec.points_ne_m is not None else "points_latlon_deg"
            problems.append((("guide_paths", k, field), f"cannot build the path: {exc.allowed}"))
    total = sum(counts.values())
    if total > MAX_MISSION_TRIGGER_POINTS:
        problems.append((("guide_paths",), f"the guide paths have {total} trigger points together; a "
                         f"mission has at most {MAX_MISSION_TRIGGER_POINTS}: space them further apart"))
    for k, e in enumerate(mission.events):
        if e.when is not None and e.when.guide_path in counts:
            n = counts[e.when.guide_path]
            if e.when.trigger_index >= n:
                problems.append((("events", k, "when", "trigger_index"),
                                 f"guide path {e.when.guide_path!r} has {n} trigger points; "
                                 f"allowed: 0..{n - 1}"))
    return problems


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission file."""
    p = Path(path)
    try:
        if p.is_dir():
            raise MissionError([f"{p}: cannot read: is a directory; give a mission file"])
        with p.open("rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise MissionError([f"{p}: cannot read: {exc.strerror or exc}"]) from None
    if len(raw) > MAX_FILE_BYTES:
        raise MissionError([f"{p}: larger than {MAX_FILE_BYTES} bytes; a mission file is at most "
                            f"{MAX_FILE_BYTES // (1024 * 1024)} MiB"])
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        msg = f"not UTF-8 text: byte 0x{raw[exc.start]:02x} at offset {exc.start}; save the file as UTF-8"
        raise MissionError([format_problem(str(p), line, (), msg)]) from None
    return parse_mission(text.removeprefix("\ufeff"), str(p))
