"""Every jsonschema the record embeds uses only what every viewer takes (Lichtblick 1.28 refuses
anyOf, oneOf, null, lists of types, enums without a type and arrays of arrays, and drops a channel
whose schema it refuses), checked by rule here and, where the viewer tool is on the machine, by
Lichtblick's own parser."""

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from record.schemas import JSON_SCHEMAS

PLAIN = {"boolean", "string", "number", "integer", "object", "array"}
VIEWER = Path("/work/shared/viewer")


def problems(schema, where):
    found = []
    banned = {"anyOf", "oneOf", "allOf", "enum", "const", "not"} & set(schema)
    if banned:
        found.append(f"{where}: uses {sorted(banned)}")
    kind = schema.get("type")
    if not isinstance(kind, str) or kind not in PLAIN:
        found.append(f"{where}: type {kind!r} is not one plain type")
    if kind == "object":
        for name, sub in schema.get("properties", {}).items():
            found += problems(sub, f"{where}.{name}")
        if isinstance(schema.get("additionalProperties"), dict):
            found.append(f"{where}: additionalProperties with a schema (a map) is not a plain object")
    if kind == "array":
        items = schema.get("items", {})
        if items.get("type") == "array":
            found.append(f"{where}: an array of arrays")
        found += problems(items, f"{where}[]")
    return found


def test_every_schema_uses_plain_types_only():
    found = [p for name, schema in JSON_SCHEMAS.items() for p in problems(schema, name)]
    assert found == []


def test_the_rules_catch_what_the_viewer_refuses():
    bad = {
        "type": "object",
        "properties": {
            "a": {"anyOf": [{"type": "number"}, {"type": "null"}]},
            "b": {"enum": ["x"]},
            "c": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
            "d": {"type": ["number", "null"]},
            "e": {"type": "object", "additionalProperties": {"type": "number"}},
        },
    }
    flagged = {p.split(":")[0] for p in problems(bad, "bad")}
    assert flagged == {"bad.a", "bad.b", "bad.c", "bad.d", "bad.e"}


@pytest.mark.skipif(
    not (VIEWER / "parseJsonSchema.cjs").exists() or shutil.which("node") is None,
    reason="the Lichtblick schema parser of ../shared/viewer is not on this machine",
)
def test_lichtblicks_own_parser_takes_every_schema(tmp_path):
    schemas = tmp_path / "schemas.json"
    schemas.write_text(json.dumps(JSON_SCHEMAS))
    out = subprocess.run(
        ["node", str(VIEWER / "check_jsonschema.cjs"), str(VIEWER / "parseJsonSchema.cjs"), str(schemas)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.count("OK") == len(JSON_SCHEMAS)
