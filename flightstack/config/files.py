"""Vehicle and mission YAML files read into the configuration sections: size limit, duplicate keys, YAML errors
with their line, vehicle files relative to the mission file.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import yaml

from flightstack.config.controller import DETECTION_RANGE_KEYS, ControllerConfig, parse_detection_range
from flightstack.config.rules import (
    _TEXT,
    ConfigError,
    _construct,
    _join,
    _read_section,
    _sequence,
    _yaml_fields,
)
from flightstack.config.schema import _TEAM, MissionConfig, VehicleConfig, VehicleEntry, _resolve_auto

#: Configuration files larger than this are refused (bytes).
MAX_FILE_BYTES = 1 << 20


# --------------------------------------------------------------------------------------------------------------------
# Files


def _yaml_error(exc: yaml.MarkedYAMLError, path: Path) -> ConfigError:
    mark = exc.problem_mark or exc.context_mark
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    problem = exc.problem or "invalid YAML"
    if isinstance(exc, yaml.constructor.ConstructorError) and "could not determine a constructor" in problem:
        return ConfigError(f"YAML tag not allowed{where}: {problem}", file=path,
                           allowed="plain YAML data only (mappings, lists, text, numbers, true/false, null); tags that "
                                   "build Python objects are refused")
    context = f" ({exc.context})" if exc.context else ""
    return ConfigError(f"YAML syntax error{where}: {problem}{context}", file=path,
                       allowed="check indentation, the ':' after each key and matching brackets and quotes")


def _reject_duplicate_keys(root: yaml.Node, path: Path) -> None:
    """PyYAML keeps the last of repeated keys silently; a repeated key is almost always a mistake."""
    seen: set[int] = set()
    stack: list[tuple[yaml.Node, str]] = [(root, "")]
    while stack:
        node, key_path = stack.pop()
        if id(node) in seen:  # aliases share nodes
            continue
        seen.add(id(node))
        if isinstance(node, yaml.MappingNode):
            first_line: dict[str, int] = {}
            for key_node, value_node in node.value:
                key = str(key_node.value) if isinstance(key_node, yaml.ScalarNode) else "?"
                line = key_node.start_mark.line + 1
                if key in first_line and key != "?":
                    raise ConfigError(f"duplicate key at line {line} (first at line {first_line[key]})",
                                      key_path=_join(key_path, key), file=path,
                                      allowed="each key at most once per mapping")
                first_line[key] = line
                stack.append((value_node, _join(key_path, key)))
        elif isinstance(node, yaml.SequenceNode):
            stack.extend((item, f"{key_path}[{i}]") for i, item in enumerate(node.value))


def _read_yaml(path: Path) -> Any:
    """Parse a YAML file (at most ``MAX_FILE_BYTES``, safe loader, no repeated keys) into plain data."""
    try:
        with path.open("rb") as stream:
            blob = stream.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError("file not found", file=path, allowed=f"an existing file (looked for {path.resolve()})") \
            from None
    except OSError as exc:
        raise ConfigError(f"cannot read the file: {exc.strerror or exc}", file=path) from None
    if len(blob) > MAX_FILE_BYTES:
        raise ConfigError(f"file too large ({path.stat().st_size} bytes)", file=path,
                          allowed=f"configuration files of at most 1 MiB ({MAX_FILE_BYTES} bytes) are read")
    try:
        text = blob.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not UTF-8 text (byte {exc.start})", file=path, allowed="a UTF-8 YAML file") from None
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
        if root is not None:
            _reject_duplicate_keys(root, path)
        data = yaml.safe_load(text)
    except yaml.MarkedYAMLError as exc:
        raise _yaml_error(exc, path) from None
    except yaml.reader.ReaderError as exc:  # a control character; its str() spans two lines
        line = text.count("\n", 0, exc.position) + 1
        raise ConfigError(f"character #x{exc.character:04x} not allowed at line {line}", file=path,
                          allowed="printable text only (no NUL or other control characters)") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"YAML error: {' '.join(str(exc).split())}", file=path) from None
    except RecursionError:
        raise ConfigError("YAML nested too deeply", file=path) from None
    if data is None:
        raise ConfigError("the file is empty", file=path, allowed="a YAML mapping of keys to values")
    return data


def vehicle_from_dict(data: Mapping[str, Any], *, source: str | os.PathLike[str] | None = None) -> VehicleConfig:
    """Build a vehicle configuration from a mapping with the keys of a vehicle file.

    Parameters
    ----------
    data : mapping
        Keys ``name``, ``mass_kg``, ``inertia_kg_m2``, ... (see :class:`VehicleConfig`).
    source : str or Path, optional
        The file the mapping came from (recorded, and named in errors).

    Returns
    -------
    VehicleConfig

    Raises
    ------
    ConfigError
        On an unknown or missing key, a wrong type or an impossible value.
    """
    source_path = Path(source) if source is not None else None
    try:
        kwargs, _ = _read_section(data, "", VehicleConfig)
        return _construct(VehicleConfig, "", {**kwargs, "source": source_path})
    except ConfigError as exc:
        raise exc._in_file(source_path) from None


def load_vehicle(path: str | os.PathLike[str]) -> VehicleConfig:
    """Load a vehicle file (``vehicles/*.yaml``).

    Parameters
    ----------
    path : str or Path
        The YAML file.

    Returns
    -------
    VehicleConfig
        With ``source`` set to ``path``.

    Raises
    ------
    ConfigError
        If the file cannot be read, is not valid YAML or does not describe a valid vehicle.
    """
    path = Path(path)
    return vehicle_from_dict(_read_yaml(path), source=path)


def _vehicle_file_loader(base_dir: Path, mission_file: Path | None) -> Callable[[Any, str], VehicleConfig]:
    """A loader of the vehicle files a mission names, relative to ``base_dir``, each file loaded once."""
    cache: dict[Path, VehicleConfig] = {}

    def load(value: Any, key_path: str) -> VehicleConfig:
        path = base_dir / _TEXT.check(value, key_path)
        resolved = path.resolve()
        if resolved not in cache:
            if not path.is_file():
                raise ConfigError(f"vehicle file not found: {resolved}", key_path=key_path, value=value,
                                  allowed=f"a vehicle YAML file, relative to the mission's folder {base_dir.resolve()}")
            where = f"{mission_file}: {key_path}" if mission_file is not None else key_path
            try:
                cache[resolved] = load_vehicle(path)
            except ConfigError as exc:
                raise exc._replace(note=f"vehicle file named by {where}") from None
        return cache[resolved]

    return load


def _controller(data: Any) -> ControllerConfig:
    kwargs, _ = _read_section({} if data is None else data, "controller", ControllerConfig, raw=DETECTION_RANGE_KEYS)
    for key in DETECTION_RANGE_KEYS:
        spec, range_m = parse_detection_range(kwargs.get(key, "auto"), f"controller.{key}")
        kwargs[key] = range_m
        kwargs[key.removesuffix("_m") + "_spec"] = spec
    return _construct(ControllerConfig, "controller", kwargs)


def _vehicle_entries(data: Any, default_vehicle: VehicleConfig | None,
                     load: Callable[[Any, str], VehicleConfig]) -> tuple[VehicleEntry, ...]:
    entries = []
    for i, item in enumerate(_sequence(data, "vehicles", _TEAM.describe())):
        path = f"vehicles[{i}]"
        kwargs, extra = _read_section(item, path, VehicleEntry, extra=("vehicle_file",))
        if "vehicle_file" in extra:
            vehicle = load(extra["vehicle_file"], f"{path}.vehicle_file")
        elif default_vehicle is not None:
            vehicle = default_vehicle
        else:
            raise ConfigError("no vehicle file", key_path=f"{path}.vehicle_file",
                              allowed="set vehicle_file at the top level of the mission (the default for all "
                                      "vehicles) or in this entry")
        entries.append(_construct(VehicleEntry, path, {**kwargs, "vehicle": vehicle}))
    return tuple(entries)


def mission_from_dict(data: Mapping[str, Any], *, source: str | os.PathLike[str] | None = None,
                      base_dir: str | os.PathLike[str] | None = None) -> MissionConfig:
    """Build a mission from a mapping with the keys of a mission file (for tests and campaigns).

    Parameters
    ----------
    data : mapping
        Keys ``name``, ``duration_s``, ``vehicle_file``, ``arena``, ``controller``, ``reference``, ``vehicles``,
        ``obstacles``, ... (see the module docstring).
    source : str or Path, optional
        The file the mapping came from (recorded, and named in errors).
    base_dir : str or Path, optional
        Folder that relative ``vehicle_file`` paths start from; default the folder of ``source``, else the current
        directory.

    Returns
    -------
    MissionConfig
        With ``auto`` detection ranges resolved.

    Raises
    ------
    ConfigError
        On an unknown or missing key, a wrong type, an impossible value, a missing vehicle file or an infeasible
        layout (start or goal outside the arena, inside an obstacle, too close to another vehicle's).
    """
    source_path = Path(source) if source is not None else None
    if base_dir is None:
        base_dir = source_path.parent if source_path is not None else Path()
    load = _vehicle_file_loader(Path(base_dir), source_path)
    try:
        kwargs, extra = _read_section(data, "", MissionConfig, extra=("vehicle_file",),
                                      raw=("controller", "vehicles"))
        default_vehicle = load(extra["vehicle_file"], "vehicle_file") if "vehicle_file" in extra else None
        kwargs["controller"] = _controller(kwargs.get("controller"))
        kwargs["vehicles"] = _vehicle_entries(kwargs["vehicles"], default_vehicle, load)
        mission = _construct(MissionConfig, "", {**kwargs, "source": source_path})
        return _resolve_auto(mission)
    except ConfigError as exc:
        raise exc._in_file(source_path) from None


def load_mission(path: str | os.PathLike[str]) -> MissionConfig:
    """Load a mission file (``missions/*.yaml``) and the vehicle files it names.

    Parameters
    ----------
    path : str or Path
        The YAML file; relative ``vehicle_file`` paths start from its folder.

    Returns
    -------
    MissionConfig
        With ``source`` set to ``path`` and ``auto`` detection ranges resolved.

    Raises
    ------
    ConfigError
        If the file cannot be read, is not valid YAML or does not describe a valid mission.
    """
    path = Path(path)
    return mission_from_dict(_read_yaml(path), source=path, base_dir=path.parent)


# --------------------------------------------------------------------------------------------------------------------
# Writing


def _file_data(value: Any) -> Any:
    """A configuration value as the plain YAML data a file would hold: a section as the mapping of its file keys,
    a tuple as a list, an unlimited range as ``inf``."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {name: _file_data(getattr(value, name)) for name in _yaml_fields(type(value))}
    if isinstance(value, tuple):
        return [_file_data(item) for item in value]
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return value


def write_mission(mission: MissionConfig, path: str | os.PathLike[str]) -> Path:
    """Write ``mission`` as a mission file that :func:`load_mission` reads back into the same mission.

    Each distinct airframe goes to a vehicle file beside it (``<stem>.vehicle<k>.yaml``), named by the entries
    that fly it. Every controller setting is written out (the profile's choices as the values they resolved to),
    and detection ranges as the numbers they resolved to, so the file does not depend on the defaults of the
    version that reads it.

    Parameters
    ----------
    mission : MissionConfig
    path : str or Path
        The mission file to write (its folder must exist).

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    airframes: list[VehicleConfig] = []
    entries = []
    for entry in mission.vehicles:
        if entry.vehicle not in airframes:
            airframes.append(entry.vehicle)
        k = airframes.index(entry.vehicle)
        entries.append({**_file_data(entry), "vehicle_file": f"{path.stem}.vehicle{k}.yaml"})
    for k, vehicle in enumerate(airframes):
        (path.parent / f"{path.stem}.vehicle{k}.yaml").write_text(
            yaml.safe_dump(_file_data(vehicle), sort_keys=False, default_flow_style=None), encoding="utf-8")
    data = {**_file_data(mission), "vehicles": entries}
    path.write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=120), encoding="utf-8")
    return path
