"""Read the string actuation of a finished design (``RESULT_DIR/design.json``).

The contract with the optimizer (schema ``characterdesign.design/1``)::

    {"schema": "characterdesign.design/1", "model": "toureiffel", "unit": "mm",
     "strings": {"count": 5, "anchors": [[x, y, z], ...], "rest_length": [...],
                 "poses": [{"name": "pose1", "length": [...], "tension": [...]}, ...]}}

Lengths and anchors are in the design's ``unit`` (any model unit: ``um``, ``mm``, ``cm``, ``dm``,
``m``, ``in``), tensions in newtons.
This module converts lengths to millimetres, the unit of the rig file.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from typing import Any

from ..units import UNIT_TO_METRE

__all__ = ["DESIGN_FILE", "SCHEMA", "StringDesign", "StringPose", "load_string_design", "string_design_from_dict"]

SCHEMA = "characterdesign.design/1"
DESIGN_FILE = "design.json"
UNIT_TO_MM = {u: 1000.0 * m for u, m in UNIT_TO_METRE.items()}  # every unit a model may use


@dataclasses.dataclass(frozen=True)
class StringPose:
    """One key pose: the length and tension of every string."""

    name: str
    """Pose name from the design."""
    length_mm: tuple[float, ...]
    """String lengths [mm], one per string."""
    tension_n: tuple[float, ...]
    """String tensions [N], one per string."""


@dataclasses.dataclass(frozen=True)
class StringDesign:
    """The string actuation of a design."""

    model: str
    """Model name (e.g. ``toureiffel``)."""
    rest_length_mm: tuple[float, ...]
    """String lengths at the rest pose [mm]; the servos' calibrated zero."""
    poses: tuple[StringPose, ...]
    """Key poses in playback order."""
    anchors_mm: tuple[tuple[float, float, float], ...] = ()
    """Anchor points of the strings on the support ring [mm] (informational; where they are
    tied to the character is design.json's ``rest_attachment``)."""
    source: str = ""
    """File the design was read from."""

    def __post_init__(self) -> None:
        n = len(self.rest_length_mm)
        if n == 0:
            raise ValueError("strings.rest_length: empty")
        for i, v in enumerate(self.rest_length_mm):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"strings.rest_length[{i}] = {v!r}: must be a finite length > 0")
        names = [p.name for p in self.poses]
        dupes = sorted({x for x in names if names.count(x) > 1})
        if dupes:
            raise ValueError(f"strings.poses: duplicate pose name(s) {dupes}")
        for p in self.poses:
            if len(p.length_mm) != n or len(p.tension_n) != n:
                raise ValueError(f"strings.poses[{p.name!r}]: needs {n} lengths and {n} tensions, got "
                                 f"{len(p.length_mm)} and {len(p.tension_n)}")
            for i, v in enumerate(p.length_mm):
                if not (math.isfinite(v) and v > 0):
                    raise ValueError(f"strings.poses[{p.name!r}].length[{i}] = {v!r}: must be a finite length > 0")
            for i, v in enumerate(p.tension_n):
                if not math.isfinite(v):
                    raise ValueError(f"strings.poses[{p.name!r}].tension[{i}] = {v!r}: must be finite")
        if self.anchors_mm and len(self.anchors_mm) != n:
            raise ValueError(f"strings.anchors: {len(self.anchors_mm)} anchors for {n} strings")

    @property
    def count(self) -> int:
        """Number of strings."""
        return len(self.rest_length_mm)

    def pose(self, name: str) -> StringPose:
        """The pose called ``name``."""
        for p in self.poses:
            if p.name == name:
                return p
        raise ValueError(f"{self.source or 'design'}: no pose named {name!r}; poses: {[p.name for p in self.poses]}")


def _numbers(value: Any, where: str) -> tuple[float, ...]:
    if not isinstance(value, list):
        raise ValueError(f"{where}: must be a list of numbers, got {type(value).__name__}")
    out = []
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{where}[{i}] = {v!r}: must be a number")
        out.append(float(v))
    return tuple(out)


def string_design_from_dict(data: Any, source: str = "") -> StringDesign:
    """Build a :class:`StringDesign` from parsed ``design.json`` data.

    Raises
    ------
    ValueError
        If the schema or unit is unknown, the design has no ``strings`` block ("this design has
        no string actuators"), or a field is malformed; the message names the file and field.
    """
    head = f"{source}: " if source else ""
    try:
        return _from_dict(data, source)
    except ValueError as exc:
        raise ValueError(head + str(exc)) from None


def _from_dict(data: Any, source: str) -> StringDesign:
    if not isinstance(data, dict):
        raise ValueError("top level must be a JSON object")
    schema = data.get("schema")
    if schema != SCHEMA:
        raise ValueError(f"schema = {schema!r}: expected {SCHEMA!r}")
    unit = data.get("unit", "mm")
    if unit not in UNIT_TO_MM:
        raise ValueError(f"unit = {unit!r}: must be one of {sorted(UNIT_TO_MM)}")
    scale = UNIT_TO_MM[unit]
    strings = data.get("strings")
    if strings is None:
        raise ValueError("this design has no string actuators (no 'strings' block); "
                         "only string-actuated designs can be played on servos")
    if not isinstance(strings, dict):
        raise ValueError("strings: must be an object")
    count = strings.get("count")
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"strings.count = {count!r}: must be an integer >= 1")
    rest = _numbers(strings.get("rest_length"), "strings.rest_length")
    if len(rest) != count:
        raise ValueError(f"strings.rest_length: {len(rest)} values for strings.count = {count}")
    anchors_raw = strings.get("anchors", [])
    if not isinstance(anchors_raw, list):
        raise ValueError("strings.anchors: must be a list of [x, y, z]")
    anchors = []
    for i, a in enumerate(anchors_raw):
        xyz = _numbers(a, f"strings.anchors[{i}]")
        if len(xyz) != 3:
            raise ValueError(f"strings.anchors[{i}] = {a!r}: must be [x, y, z]")
        anchors.append(tuple(v * scale for v in xyz))
    poses_raw = strings.get("poses")
    if not isinstance(poses_raw, list) or not poses_raw:
        raise ValueError("strings.poses: must be a non-empty list of poses")
    poses = []
    for j, p in enumerate(poses_raw):
        if not isinstance(p, dict):
            raise ValueError(f"strings.poses[{j}]: must be an object")
        name = p.get("name", f"pose{j + 1}")
        if not isinstance(name, str) or not name:
            raise ValueError(f"strings.poses[{j}].name = {name!r}: must be a non-empty string")
        length = _numbers(p.get("length"), f"strings.poses[{j}].length")
        if "tension" not in p:
            raise ValueError(f"strings.poses[{j}] ({name!r}): missing 'tension' [N]")
        tension = _numbers(p.get("tension"), f"strings.poses[{j}].tension")
        if len(length) != count or len(tension) != count:
            raise ValueError(f"strings.poses[{j}] ({name!r}): needs {count} lengths and tensions, got "
                             f"{len(length)} and {len(tension)}")
        poses.append(StringPose(name=name, length_mm=tuple(v * scale for v in length), tension_n=tension))
    model = data.get("model", "")
    return StringDesign(model=str(model), rest_length_mm=tuple(v * scale for v in rest), poses=tuple(poses),
                        anchors_mm=tuple(anchors), source=source)


def load_string_design(path: str | pathlib.Path) -> StringDesign:
    """Read the string actuation from a result folder or a ``design.json`` file.

    Parameters
    ----------
    path : str or Path
        ``RESULT_DIR`` (containing ``design.json``) or the JSON file itself.
    """
    path = pathlib.Path(path)
    file = path / DESIGN_FILE if path.is_dir() else path
    try:
        text = file.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"{file}: design file not found (expected RESULT_DIR/{DESIGN_FILE})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{file}: not valid JSON: {exc}") from None
    return string_design_from_dict(data, source=str(file))
