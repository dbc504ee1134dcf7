"""Mission files in the formats ground stations use, in the local frame (MAV_FRAME_LOCAL_NED, metres, z down).

Two formats, chosen by suffix:

- `.waypoints`: QGC WPL 110 text, as MAVProxy and Mission Planner read and write it. Line 1 is
  `QGC WPL 110`; every further line is one mission item, 12 tab-separated columns:
  `seq current frame command param1 param2 param3 param4 x y z autocontinue`.
  MAVProxy and Mission Planner store the home position as line seq 0 (a global-frame item); our
  local-frame files do not: every line is a real mission item, and seq must run 0, 1, 2, ... in
  file order. On reading, any whitespace separates columns and blank lines and MAVProxy's `#`
  comment lines are skipped; on writing, columns are tab-separated and floats are written with
  full precision (`repr`), NaN as `nan`, so a file round-trips exactly.
- `.plan`: QGroundControl JSON (fileType "Plan", version 1). mission.items holds SimpleItems with
  "command", "frame", "params" (7 values: param1..4, x, y, z; null = NaN), "autoContinue",
  "doJumpId". The item's seq is its index; a plan has no "current" flag, so items load with
  current = 0 and saving drops it. Geofences and rally points are not supported (written empty,
  refused on reading rather than silently dropped).

Every item is checked with `autopilot.mission_item.validate_item`; any problem is a
MissionFileError naming the file, the line (or plan item index) and the field. Files are written
whole or not at all (temporary file, then rename).
"""

from __future__ import annotations

import json
import math
import os
import re
import reprlib
from pathlib import Path
from typing import Iterable

from autopilot.mission_item import MAV_FRAME_LOCAL_NED, MissionItem, MissionItemError, validate_item

WPL_HEADER = "QGC WPL 110"
WPL_COLUMNS = ("seq", "current", "frame", "command", "param1", "param2", "param3", "param4",
               "x", "y", "z", "autocontinue")
_INT_COLUMNS = frozenset({"seq", "current", "frame", "command", "autocontinue"})
PLAN_PARAM_FIELDS = ("param1", "param2", "param3", "param4", "x", "y", "z")  # order of "params"
_INT_RE = re.compile(r"[+-]?\d+")
_MAV_FRAME_GLOBAL = 0


class MissionFileError(ValueError):
    """A mission file that cannot be read or written.

    Attributes: `path` (str), `line` (1-based line of a .waypoints file, or of a JSON syntax
    error, else None), `item_index` (0-based index in a .plan's mission.items, else None),
    `field` (the column, key or MissionItem field at fault, or None), `reason` (the
    MissionItemError reason when an item was refused, else None).
    """

    def __init__(self, path: str | os.PathLike, message: str, *, line: int | None = None,
                 item_index: int | None = None, field: str | None = None, reason: str | None = None) -> None:
        self.path = str(path)
        self.line = line
        self.item_index = item_index
        self.field = field
        self.reason = reason
        where = self.path
        if line is not None:
            where += f":{line}"
        if item_index is not None:
            where += f": mission.items[{item_index}]"
        what = f"field '{field}': " if field is not None else ""
        super().__init__(f"{where}: {what}{message}")


# ---------------------------------------------------------------- public API

def load_mission(path: str | os.PathLike) -> list[MissionItem]:
    """Read a `.waypoints` or `.plan` file; every item is validated."""
    parse, _ = _format_of(path)
    try:
        text = Path(path).read_text(encoding="utf-8-sig")  # -sig: tolerate a BOM from Windows tools
    except UnicodeDecodeError as e:
        raise MissionFileError(path, f"not UTF-8 text ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise MissionFileError(path, f"cannot read: {e.strerror or e}") from None
    try:
        return parse(text, str(path))
    except RecursionError:      # whatever in the file is nested too deep to look at
        raise MissionFileError(path, "nested too deeply for a mission file") from None


def save_mission(path: str | os.PathLike, items: Iterable[MissionItem]) -> None:
    """Write items to a `.waypoints` or `.plan` file; refuses (writing nothing) any item load_mission would."""
    _, fmt = _format_of(path)
    items = list(items)
    for i, item in enumerate(items):
        _check_for_save(path, i, item)
    try:
        _write_atomically(Path(path), fmt(items))
    except OSError as e:
        raise MissionFileError(path, f"cannot write: {e.strerror or e}") from None


def _format_of(path):
    """(parse, format) functions for the file's suffix."""
    suffix = Path(path).suffix.lower()
    if suffix not in _FORMATS:
        raise MissionFileError(path, f"unknown mission file suffix {suffix!r} (use .waypoints or .plan)",
                               field="suffix")
    return _FORMATS[suffix]


def _check_for_save(path, index: int, item: MissionItem) -> None:
    def fail(field, message, reason=None):
        return MissionFileError(path, message, item_index=index, field=field, reason=reason)

    if not isinstance(item, MissionItem):
        raise fail(None, f"{type(item).__name__} is not a MissionItem")
    if item.seq != index:
        raise fail("seq", f"seq {item.seq} out of order: expected {index}")
    if item.mission_type != 0:
        raise fail("mission_type", f"{item.mission_type}: only MAV_MISSION_TYPE_MISSION (0) is stored in mission files")
    for flag in ("current", "autocontinue"):
        if getattr(item, flag) not in (0, 1):
            raise fail(flag, f"{getattr(item, flag)!r} must be 0 or 1")
    try:
        validate_item(item)
    except MissionItemError as e:
        raise fail(e.field, e.message, e.reason) from None


def _write_atomically(path: Path, text: str) -> None:
    # A crash or full disk mid-write must not leave half a mission where a good one was.
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------- QGC WPL 110

def _parse_waypoints(text: str, path: str) -> list[MissionItem]:
    lines = text.splitlines()
    if not lines or lines[0].strip() != WPL_HEADER:
        got = lines[0].strip() if lines else "an empty file"
        raise MissionFileError(path, f"expected {WPL_HEADER!r}, got {got!r}", line=1, field="header")

    items: list[MissionItem] = []
    for lineno, raw in enumerate(lines[1:], start=2):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        tokens = line.split()
        if len(tokens) != len(WPL_COLUMNS):
            raise MissionFileError(
                path, f"expected {len(WPL_COLUMNS)} columns ({' '.join(WPL_COLUMNS)}), got {len(tokens)}",
                line=lineno, field="columns")
        values = {name: _parse_number(tok, name, path, lineno) for name, tok in zip(WPL_COLUMNS, tokens)}

        expected = len(items)
        if values["seq"] != expected:
            raise MissionFileError(
                path, f"seq {values['seq']} out of order: expected {expected} "
                      "(every line is a mission item, numbered 0, 1, 2, ... in file order)",
                line=lineno, field="seq")
        for flag in ("current", "autocontinue"):
            if values[flag] not in (0, 1):
                raise MissionFileError(path, f"{values[flag]} must be 0 or 1", line=lineno, field=flag)

        item = MissionItem(**values)
        try:
            validate_item(item)
        except MissionItemError as e:
            message = e.message
            if e.field == "frame" and item.seq == 0 and item.frame == _MAV_FRAME_GLOBAL:
                message += ("; this looks like a Mission Planner/MAVProxy home line: local-frame files have "
                            f"no home item, every line is a mission item in frame {MAV_FRAME_LOCAL_NED}")
            raise MissionFileError(path, message, line=lineno, field=e.field, reason=e.reason) from None
        items.append(item)
    return items


def _parse_number(token: str, column: str, path: str, lineno: int) -> int | float:
    if column in _INT_COLUMNS:
        if not _INT_RE.fullmatch(token):
            raise MissionFileError(path, f"{token!r} is not an integer", line=lineno, field=column)
        return int(token)
    try:
        if "_" in token:  # Python's float() accepts '1_0'; no ground station writes it
            raise ValueError
        return float(token)
    except ValueError:
        raise MissionFileError(path, f"{token!r} is not a number", line=lineno, field=column) from None


def _format_waypoints(items: list[MissionItem]) -> str:
    out = [WPL_HEADER]
    for it in items:
        ints = (it.seq, it.current, it.frame, it.command)
        floats = (it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z)
        out.append("\t".join([*(str(int(v)) for v in ints), *(repr(float(v)) for v in floats), str(int(it.autocontinue))]))
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------- QGC .plan

def _parse_plan(text: str, path: str) -> list[MissionItem]:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise MissionFileError(path, f"invalid JSON: {e.msg} (column {e.colno})", line=e.lineno, field="json") from None
    except RecursionError:      # arrays or objects nested thousands deep: no plan looks like that
        raise MissionFileError(path, "invalid JSON: nested too deeply for a plan", field="json") from None

    def top(field, message):
        return MissionFileError(path, message, field=field)

    if not isinstance(doc, dict):
        raise top("fileType", "top level is not a JSON object")
    if doc.get("fileType") != "Plan":
        raise top("fileType", f"expected \"Plan\", got {_short(doc.get('fileType'))}")
    if doc.get("version") != 1:
        raise top("version", f"expected 1, got {_short(doc.get('version'))}")
    mission = doc.get("mission")
    if not isinstance(mission, dict):
        raise top("mission", "missing or not an object")
    if mission.get("version", 2) != 2:
        raise top("mission.version", f"expected 2, got {_short(mission.get('version'))}")
    raw_items = mission.get("items")
    if not isinstance(raw_items, list):
        raise top("mission.items", "missing or not a list")
    # Refuse what we would otherwise drop on the floor.
    fence = doc.get("geoFence") or {}
    if isinstance(fence, dict) and (fence.get("polygons") or fence.get("circles")):
        raise top("geoFence", "geofences are not supported: leave polygons and circles empty")
    rally = doc.get("rallyPoints") or {}
    if isinstance(rally, dict) and rally.get("points"):
        raise top("rallyPoints", "rally points are not supported: leave points empty")

    return [_parse_plan_item(raw, i, path) for i, raw in enumerate(raw_items)]


def _parse_plan_item(raw, index: int, path: str) -> MissionItem:
    def fail(field, message, reason=None):
        return MissionFileError(path, message, item_index=index, field=field, reason=reason)

    if not isinstance(raw, dict):
        raise fail(None, "item is not a JSON object")
    if raw.get("type") != "SimpleItem":
        raise fail("type", f"{_short(raw.get('type'))}: only \"SimpleItem\" is supported (no survey/complex items)")
    for key in ("command", "frame"):
        if not _is_int(raw.get(key)):
            raise fail(key, f"{_short(raw.get(key))} is not an integer")
    if "doJumpId" in raw and not _is_int(raw["doJumpId"]):
        raise fail("doJumpId", f"{_short(raw['doJumpId'])} is not an integer")
    if not isinstance(raw.get("autoContinue"), bool):
        raise fail("autoContinue", f"{_short(raw.get('autoContinue'))} is not true or false")
    params = raw.get("params")
    if not isinstance(params, list) or len(params) != 7:
        raise fail("params", f"expected a list of 7 values (param1..4, x, y, z), got {_short(params)}")
    values = {}
    for k, (name, v) in enumerate(zip(PLAN_PARAM_FIELDS, params)):
        if v is None:
            values[name] = math.nan  # QGC writes NaN as null
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            values[name] = float(v)
        else:
            raise fail(f"params[{k}]", f"{_short(v)} is not a number or null")

    item = MissionItem(seq=index, frame=raw["frame"], command=raw["command"], current=0,
                       autocontinue=int(raw["autoContinue"]), **values)
    try:
        validate_item(item)
    except MissionItemError as e:
        if e.field in PLAN_PARAM_FIELDS:  # name the JSON slot the user has to edit
            raise fail(f"params[{PLAN_PARAM_FIELDS.index(e.field)}]", f"{e.field} = {e.message}", e.reason) from None
        raise fail(e.field, e.message, e.reason) from None
    return item


def _short(v) -> str:
    """repr of a value from a file, bounded in length and depth (a file may hold anything)."""
    return reprlib.repr(v)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _format_plan(items: list[MissionItem]) -> str:
    def param(v: float):
        return None if math.isnan(v) else float(v)

    plan_items = [
        {
            "autoContinue": bool(it.autocontinue),
            "command": int(it.command),
            "doJumpId": it.seq + 1,  # QGC numbers items from 1
            "frame": int(it.frame),
            "params": [param(getattr(it, name)) for name in PLAN_PARAM_FIELDS],
            "type": "SimpleItem",
        }
        for it in items
    ]
    doc = {
        "fileType": "Plan",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "groundStation": "rolling-spider-sitl",
        "mission": {
            "cruiseSpeed": 1,
            "firmwareType": 12,  # MAV_AUTOPILOT_PX4: the autopilot speaks PX4's dialect
            "hoverSpeed": 1,
            "items": plan_items,
            # QGC requires a home; it is a lat/lon/alt placeholder here, ignored in the local frame.
            "plannedHomePosition": [0, 0, 0],
            "vehicleType": 2,  # MAV_TYPE_QUADROTOR
            "version": 2,
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }
    return json.dumps(doc, indent=4, allow_nan=False) + "\n"


_FORMATS = {
    ".waypoints": (_parse_waypoints, _format_waypoints),
    ".plan": (_parse_plan, _format_plan),
}
