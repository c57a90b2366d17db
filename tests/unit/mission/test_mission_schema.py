"""The validator and the JSON Schema agree on every test mission, good and bad.

The schema judges JSON documents; a mission file becomes one as the loader reads it. Where there is
no JSON document (YAML the loader refuses, NaN or infinity, keys that are no strings, dates), the
schema's verdict is "refused". The validator's verdict is the stage that refused the file:

- ``read``: the file or its YAML (syntax, duplicate keys, sizes);
- ``fields``: a field on its own (type, range, required, unknown key, list length, uniqueItems);
- ``rules``: only rules within one section that JSON Schema cannot say (``MODEL_ONLY_RULE``: a
  range's low <= high, exactly one of two keys, a path of distinct points, one override per sysid);
- ``mission``: the whole-mission checks (names, references, sysids across formations, FCM
  consistency, path geometry and sizes), which the schema cannot say either;
- ``ok``.

The schema refuses exactly the files refused at ``read`` or ``fields``; ``docs/mission-format.md``
lists the ``rules`` and ``mission`` checks as those the schema does not make.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError
from test_export_plan import LATLON
from test_mission_cli import SPLIT
from test_mission_limits import FULL, absurd_values, edited, numeric_leaves
from test_mission_malformed import BASE, CASES

from fcs_companion.errors import MissionError
from fcs_companion.mission import parse_mission
from fcs_companion.mission.loader import compose_yaml
from fcs_companion.mission.model import MODEL_ONLY_RULE, SCHEMA_DIALECT, SCHEMA_ID, Mission

ROOT = Path(__file__).resolve().parents[3]
SCHEMA = json.loads((ROOT / "mission_files" / "mission.schema.json").read_text(encoding="utf-8"))
VALIDATOR = jsonschema.Draft202012Validator(SCHEMA, format_checker=jsonschema.FormatChecker())
SCHEMA_REFUSES = {"read", "fields"}
"""The validator's stages whose refusals the schema makes too; the others it cannot express."""
GOOD = {**{p.name: p.read_text(encoding="utf-8") for p in sorted((ROOT / "mission_files").glob("*.yaml"))},
        "BASE": BASE, "SPLIT": SPLIT, "LATLON": LATLON, "FULL": FULL}


class _NoJsonError(Exception):
    pass


def json_document(data: Any) -> Any:
    """``data`` as a JSON document; _NoJsonError where JSON has no such value."""
    if isinstance(data, dict):
        if not all(isinstance(k, str) for k in data):
            raise _NoJsonError("a key that is no string")
        return {k: json_document(v) for k, v in data.items()}
    if isinstance(data, list):
        return [json_document(v) for v in data]
    if isinstance(data, float) and not math.isfinite(data):
        raise _NoJsonError("NaN or infinity")
    if data is None or isinstance(data, (str, bool, int, float)):
        return data
    raise _NoJsonError(type(data).__name__)


@functools.lru_cache(maxsize=256)
def verdicts(content: str | bytes) -> tuple[str, bool]:
    """(the validator's stage, whether the schema accepts) for one file's content."""
    try:
        text = content.decode("utf-8") if isinstance(content, bytes) else content
        root, data = compose_yaml(text, "m.yaml")
    except (UnicodeDecodeError, MissionError):
        return "read", False
    try:
        accepted = VALIDATOR.is_valid(json_document(data))
    except _NoJsonError:
        accepted = False
    if root is None:
        return "read", accepted  # an empty file: no document at all
    try:
        Mission.model_validate(data, context={"defer_references": True})
    except ValidationError as exc:
        kinds = {err["type"] for err in exc.errors()}
        return ("rules" if kinds == {MODEL_ONLY_RULE} else "fields"), accepted
    try:
        parse_mission(text)
    except MissionError:
        return "mission", accepted
    return "ok", accepted


def test_schema_names_its_dialect_and_id() -> None:
    assert (SCHEMA["$schema"], SCHEMA["$id"]) == (SCHEMA_DIALECT, SCHEMA_ID)
    assert list(SCHEMA)[:2] == ["$schema", "$id"]
    jsonschema.Draft202012Validator.check_schema(SCHEMA)


@pytest.mark.parametrize("name", list(GOOD))
def test_good_missions_pass_both(name: str) -> None:
    assert verdicts(GOOD[name]) == ("ok", True)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_missions_get_the_same_verdict(case: Any) -> None:
    stage, accepted = verdicts(case.content())
    assert stage != "ok"
    assert accepted == (stage not in SCHEMA_REFUSES), (stage, accepted)


def test_each_kind_of_verdict_occurs() -> None:
    """The cases reach every stage, so the agreement above is tested for each."""
    stages = {verdicts(c.content())[0] for c in CASES}
    assert stages == {"read", "fields", "rules", "mission"}


_BASE_DATA = yaml.safe_load(FULL)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(numeric_leaves(_BASE_DATA)), absurd_values()),
                min_size=1, max_size=3))
def test_absurd_values_get_the_same_verdict(edits: list[tuple[Any, Any]]) -> None:
    text = yaml.safe_dump(edited(_BASE_DATA, edits), sort_keys=False)
    stage, accepted = verdicts(text)
    assert accepted == (stage not in SCHEMA_REFUSES), (stage, edits)
