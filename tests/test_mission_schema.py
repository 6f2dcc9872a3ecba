"""The mission JSON Schema (``mavquad schema``, mavquad/schemas/mission.schema.json): current,
valid for every shipped mission, refusing what load_mission refuses key by key, and pointed at
by each shipped mission's first line (``#:schema``, read by Taplo / Even Better TOML).

``jsonschema`` is not a dependency of the test extra, so the schema is checked here by a small
validator of exactly the keywords it uses (an unknown keyword fails the test: a schema that
grows a keyword must grow the check too).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from mavquad.cli import main
from mavquad.mission import SCHEMA_PATH, MissionError, mission_schema_text, parse_mission

REPO = Path(__file__).resolve().parents[1]
SHIPPED = sorted(p for p in (REPO / "missions").rglob("*.toml") if p.parent.name != "arena")
ARENAS = sorted((REPO / "missions" / "arena").glob("*.toml"))
ANNOTATIONS = {"title", "description", "default", "x-unit", "$schema", "$id", "$defs"}


def schema_errors(value, schema: dict, root: dict, path: str = "") -> list:
    """The places where ``value`` breaks ``schema`` (draft 2020-12, the keywords the mission schema uses)."""
    errors: list = []
    for key in schema:
        if key not in ANNOTATIONS and key not in CHECKS:
            raise AssertionError(f"keyword {key!r} at {path or '<root>'}: not checked by this test's validator")
    for key, rule in schema.items():
        if key in CHECKS:
            errors += CHECKS[key](value, rule, schema, root, path)
    return errors


def _type(value, rule, schema, root, path):
    ok = {"object": isinstance(value, dict), "array": isinstance(value, list), "string": isinstance(value, str),
          "boolean": isinstance(value, bool), "integer": isinstance(value, int) and not isinstance(value, bool),
          "number": isinstance(value, (int, float)) and not isinstance(value, bool)}[rule]
    return [] if ok else [f"{path}: not {rule}"]


def _number(test):
    def check(value, rule, schema, root, path):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return []
        return [] if test(value, rule) else [f"{path}: {value} out of bounds ({rule})"]
    return check


def _properties(value, rule, schema, root, path):
    if not isinstance(value, dict):
        return []
    return [e for k, v in value.items() if k in rule for e in schema_errors(v, rule[k], root, f"{path}.{k}")]


def _additional(value, rule, schema, root, path):
    assert rule is False, rule
    if not isinstance(value, dict):
        return []
    return [f"{path}.{k}: unknown key" for k in value if k not in schema.get("properties", {})]


def _items(value, rule, schema, root, path):
    return [e for i, v in enumerate(value) for e in schema_errors(v, rule, root, f"{path}[{i}]")] \
        if isinstance(value, list) else []


def _sized(test, kind):
    def check(value, rule, schema, root, path):
        if not isinstance(value, kind):
            return []
        return [] if test(len(value), rule) else [f"{path}: size {len(value)} ({rule})"]
    return check


def _ref(value, rule, schema, root, path):
    assert rule.startswith("#/$defs/"), rule
    return schema_errors(value, root["$defs"][rule[len("#/$defs/"):]], root, path)


def _any_of(value, rule, schema, root, path):
    results = [schema_errors(value, s, root, path) for s in rule]
    return [] if any(not r for r in results) else [f"{path}: matches none of anyOf"] + min(results, key=len)


def _one_of(value, rule, schema, root, path):
    results = [schema_errors(value, s, root, path) for s in rule]
    passed = sum(not r for r in results)
    return [] if passed == 1 else [f"{path}: matches {passed} of oneOf"] + (min(results, key=len) if not passed else [])


CHECKS = {
    "type": _type,
    "properties": _properties,
    "additionalProperties": _additional,
    "required": lambda v, rule, s, root, path: [f"{path}.{k}: missing" for k in rule if isinstance(v, dict)
                                               and k not in v],
    "enum": lambda v, rule, s, root, path: [] if v in rule else [f"{path}: {v!r} not in {rule}"],
    "const": lambda v, rule, s, root, path: [] if v == rule else [f"{path}: {v!r} is not {rule!r}"],
    "minimum": _number(lambda v, r: v >= r),
    "maximum": _number(lambda v, r: v <= r),
    "exclusiveMinimum": _number(lambda v, r: v > r),
    "items": _items,
    "minItems": _sized(lambda n, r: n >= r, list),
    "maxItems": _sized(lambda n, r: n <= r, list),
    "maxLength": _sized(lambda n, r: n <= r, str),
    "maxProperties": _sized(lambda n, r: n <= r, dict),
    "pattern": lambda v, rule, s, root, path: [] if not isinstance(v, str) or re.search(rule, v) else
    [f"{path}: {v!r} does not match {rule}"],
    "not": lambda v, rule, s, root, path: [] if schema_errors(v, rule, root, path) else [f"{path}: matches not"],
    "$ref": _ref,
    "anyOf": _any_of,
    "oneOf": _one_of,
    "allOf": lambda v, rule, s, root, path: [e for sub in rule for e in schema_errors(v, sub, root, path)],
    "if": lambda v, rule, s, root, path: [] if schema_errors(v, rule, root, path) else
    schema_errors(v, s.get("then", {}), root, path),
    "then": lambda v, rule, s, root, path: [],  # applied by "if"
}


@pytest.fixture(scope="module")
def schema() -> dict:
    return json.loads(SCHEMA_PATH.read_text(encoding="utf-8"))


def test_schema_command_prints_the_shipped_schema(capsys, tmp_path):
    assert main(["schema"]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    assert out == SCHEMA_PATH.read_text(encoding="utf-8") == mission_schema_text(), \
        "mavquad/schemas/mission.schema.json is out of date: mavquad schema --out mavquad/schemas/mission.schema.json"
    parsed = json.loads(out)
    assert parsed["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert main(["schema", "--out", str(tmp_path / "s.json")]) == 0
    assert capsys.readouterr().out == "" and (tmp_path / "s.json").read_text(encoding="utf-8") == out


def test_schema_through_the_console(tmp_path):
    p = subprocess.run([sys.executable, "-m", "mavquad", "schema"], capture_output=True, text=True, timeout=60,
                       cwd=tmp_path)
    assert p.returncode == 0 and p.stderr == ""
    assert json.loads(p.stdout)["properties"]["mission"] == {"$ref": "#/$defs/MissionTable",
                                                             "description": "What the run is called and how long "
                                                                            "it flies.", "title": "mission"}


def test_every_table_refuses_unknown_keys_and_states_units_and_bounds(schema):
    tables = {name: d for name, d in schema["$defs"].items() if d.get("type") == "object"}
    assert len(tables) >= 15
    for name, d in tables.items():
        assert d["additionalProperties"] is False, name
        assert d.get("description"), name
    assert schema["additionalProperties"] is False
    duration = schema["$defs"]["MissionTable"]["properties"]["duration_s"]
    assert (duration["minimum"], duration["maximum"], duration["x-unit"]) == (0.1, 3600.0, "s")
    assert duration["description"].startswith("Flight time")
    assert schema["$defs"]["Controller_autopilot"]["properties"]["interface"]["enum"] == ["position"]
    assert "gains" not in schema["$defs"]["Controller_autopilot"]["properties"]
    assert schema["$defs"]["WaypointTable"]["properties"]["acceptance_radius_m"] == {
        "default": 0.1, "description": "When the bridge counts it reached (the bridge only).", "exclusiveMinimum": 0.0,
        "maximum": 1000.0, "title": "acceptance_radius_m", "type": "number", "x-unit": "m"}


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.relative_to(REPO / "missions").as_posix())
def test_shipped_mission_carries_the_schema_line_and_validates(path, schema):
    first = path.read_text(encoding="utf-8").splitlines()[0]
    assert first == f"#:schema {Path(os.path.relpath(SCHEMA_PATH, path.parent)).as_posix()}", first
    assert (path.parent / first.split(" ", 1)[1]).resolve() == SCHEMA_PATH
    assert schema_errors(tomllib.loads(path.read_text(encoding="utf-8")), schema, schema) == []


def test_arena_files_are_not_missions():
    # missions/arena/ holds arena files (studies/arena.py, their own format): no mission schema line
    assert ARENAS
    for path in ARENAS:
        assert not path.read_text(encoding="utf-8").startswith("#:schema"), path


BASE = (REPO / "missions" / "thesis" / "pid_waypoint.toml").read_text(encoding="utf-8")


def _edit(path: tuple, value):
    def f(d: dict) -> dict:
        node = d
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value
        return d
    return f


#: (id, edit of the parsed BASE, load_mission's key) -- refused by both the schema and the models
REFUSED = [
    ("unknown-top", _edit(("extra",), 1), "extra"),
    ("unknown-mission-key", _edit(("mission", "speed"), 1), "mission.speed"),
    ("unknown-waypoint-key", _edit(("waypoints", 0, "speed"), 1), "waypoints[0].speed"),
    ("unknown-gain", _edit(("controller", "gains", "kp_z"), 1.0), "controller.gains.kp_z"),
    ("unknown-noise", _edit(("sitl", "noise"), {"baro_m": 0.1}), "sitl.noise.baro_m"),
    ("bool-as-number", _edit(("controller", "rate_hz"), True), "controller.rate_hz"),
    ("rate-too-high", _edit(("controller", "rate_hz"), 5000.0), "controller.rate_hz"),
    ("negative-duration", _edit(("mission", "duration_s"), -1.0), "mission.duration_s"),
    ("two-element-position", _edit(("waypoints", 0, "position_m"), [1.0, 1.0]), "waypoints[0].position_m"),
    ("bad-wind", _edit(("sitl", "wind"), "hurricane"), "sitl.wind"),
    ("bad-controller", _edit(("controller", "name"), "smc9"), "controller.name"),
    ("interface-unsupported", _edit(("controller", "interface"), "position"), "controller.interface"),
    ("unsafe-name", _edit(("mission", "name"), "../x"), "mission.name"),
    ("name-dotdot", _edit(("mission", "name"), "a..b"), "mission.name"),
    ("float-seed", _edit(("sitl", "seed"), 1.5), "sitl.seed"),
    ("zero-acceptance", _edit(("waypoints", 0, "acceptance_radius_m"), 0), "waypoints[0].acceptance_radius_m"),
    ("gain-1e308", _edit(("controller", "gains", "kp_att"), 1e308), "controller.gains.kp_att"),
    ("missing-table", lambda d: {k: v for k, v in d.items() if k != "start"}, "start"),
]


@pytest.mark.parametrize("edit, key", [c[1:] for c in REFUSED], ids=[c[0] for c in REFUSED])
def test_schema_refuses_what_the_models_refuse(schema, edit, key):
    d = tomllib.loads(BASE)
    assert schema_errors(d, schema, schema) == [] and parse_mission(d).name == "pid_waypoint"
    d = edit(tomllib.loads(BASE))
    assert schema_errors(d, schema, schema), key
    with pytest.raises(MissionError) as e:
        parse_mission(d, "m.toml")
    assert e.value.key == key, str(e.value)


def test_the_validator_of_this_test_sees_every_kind_of_break(schema):
    number = {"type": "number", "minimum": 0, "maximum": 1}
    assert schema_errors(0.5, number, schema) == [] and schema_errors(1, number, schema) == []
    assert schema_errors(True, number, schema) and schema_errors(2, number, schema)
    assert schema_errors("a", number, schema)
    assert schema_errors(math.inf, number, schema)
    with pytest.raises(AssertionError, match="not checked"):
        schema_errors(1, {"multipleOf": 2}, schema)


def _taplo():
    found = shutil.which("taplo", path=str(Path(sys.executable).parent)) or shutil.which("taplo")
    if found is None:
        pytest.skip("taplo (the TOML toolkit behind Even Better TOML; the test extra installs it) is not installed")
    return found


def test_taplo_reads_the_schema_line_of_every_shipped_mission(tmp_path):
    # The editors' own checker: it follows each file's relative #:schema line (a wrong path or a
    # schema it cannot read fails the lint) and finds nothing wrong in any shipped mission...
    taplo = _taplo()
    done = subprocess.run([taplo, "lint", *map(str, SHIPPED)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    # ... while in a broken one it names the problems, as an editor's red squiggles would.
    text = (REPO / "missions" / "thesis" / "pid_waypoint.toml").read_text(encoding="utf-8")
    lines = text.splitlines(keepends=True)
    lines[0] = f"#:schema {SCHEMA_PATH.as_posix()}\n"
    broken = "".join(lines).replace("rate_hz = 250.0", "rate_hz = 5000.0\nrate = 3", 1)
    (tmp_path / "broken.toml").write_text(broken, encoding="utf-8")
    done = subprocess.run([taplo, "lint", str(tmp_path / "broken.toml")], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode != 0
    assert "5000.0 is greater than the maximum of 1000.0" in done.stderr
    assert "'rate' was unexpected" in done.stderr
