"""One source for every parameter: a stage's dataclass config carries each setting's default and
a one-line description (field metadata), and one parser builds the dataclass from a mapping.

    @dataclass(frozen=True)
    class SelectorConfig:
        num_keyframes: int = setting(5, "frames to select (N)")

    config_from_dict(SelectorConfig, {"num_keyframes": 7})        # YAML, ROS parameters, checkpoints
    config_from_dict(AnimatorConfig, {"global_opt.iterations": 3}) # flat dotted keys for nested configs
    for item in flat_settings(SelectorConfig): ...                # name, default, description

ROS nodes declare their parameters from `flat_settings` (cha_ros.node_tools.declare_config), and
parameter YAML files only override. Values are converted to the type of the field's default
(bool, int, float, str, tuples of those, nested dataclasses); a value of another kind (e.g. a
Material where the default is a preset name) passes unchanged, and unknown keys raise ValueError.
"""
from __future__ import annotations

import dataclasses
from dataclasses import MISSING
from pathlib import Path
from typing import Any, Iterator, Mapping, NamedTuple, TypeVar

T = TypeVar("T")


def setting(default: Any = MISSING, description: str = "", *, factory: Any = MISSING, ros: bool = True,
            names: Mapping[str, Any] | None = None) -> Any:
    """A dataclass field with its default (or default factory) and a one-line description.

    ros=False keeps a field out of the ROS parameters (values no parameter can carry).
    names: for a mapping field, words that stand for its values in flat settings (ROS
    parameters have no null), e.g. {"auto": None, "keep": True, "drop": False}; the mapping is
    then flattened to `field.key` string settings."""
    if not description:
        raise ValueError("every setting needs a description")
    metadata = {"description": description, "ros": ros, "names": dict(names or {})}
    if factory is not MISSING:
        return dataclasses.field(default_factory=factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


class Setting(NamedTuple):
    """One leaf setting of a (nested) config: dotted name, default value, description."""

    name: str
    default: Any
    description: str


def _default_of(item: dataclasses.Field) -> Any:
    if item.default is not MISSING:
        return item.default
    if item.default_factory is not MISSING:
        return item.default_factory()
    return MISSING


def flat_settings(config: Any, prefix: str = "") -> Iterator[Setting]:
    """Every ROS-representable leaf of a config class or instance, nested configs as `outer.inner`.

    An instance gives its current values as defaults. Fields marked ros=False and fields whose
    value no ROS parameter can carry (None, mappings, objects, empty or mixed lists) are left out."""
    instance = config if not isinstance(config, type) else None
    for item in dataclasses.fields(config):
        if not item.metadata.get("ros", True):
            continue
        value = getattr(instance, item.name) if instance is not None else _default_of(item)
        name = f"{prefix}{item.name}"
        description = item.metadata.get("description", "")
        names = item.metadata.get("names")
        if dataclasses.is_dataclass(value):
            yield from flat_settings(value, f"{name}.")
        elif names and isinstance(value, Mapping):
            word = {_name_key(v): k for k, v in names.items()}
            for key, entry in value.items():
                yield Setting(f"{name}.{key}", word[_name_key(entry)], f"{description} ({key}: {', '.join(names)})")
        elif not _ros_representable(value):
            continue
        else:
            yield Setting(name, list(value) if isinstance(value, tuple) else value,
                          description or f"{type(config).__name__ if instance is not None else config.__name__}"
                                         f".{item.name}")


def _name_key(value: Any) -> tuple[type, Any]:
    return type(value), value  # True and 1 are equal in a dict; their names must not be


def _decode_names(name: str, values: Mapping, names: Mapping[str, Any]) -> dict:
    decoded = {}
    for key, value in values.items():
        if isinstance(value, str):
            if value not in names:
                raise ValueError(f"{name}.{key} must be one of {sorted(names)}, got {value!r}")
            value = names[value]
        decoded[key] = value
    return decoded


def _ros_representable(value: Any) -> bool:
    scalar = (bool, int, float, str)
    if isinstance(value, (tuple, list)):
        return bool(value) and all(isinstance(v, scalar) for v in value) and len({type(v) for v in value}) == 1
    return isinstance(value, scalar)


def _convert(name: str, value: Any, default: Any) -> Any:
    if isinstance(default, bool):
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        if not isinstance(value, (bool, int)) or isinstance(value, int) and value not in (0, 1):
            raise ValueError(f"{name} must be true or false, got {value!r}")
        return bool(value)
    if isinstance(default, int):
        if isinstance(value, bool) or float(value) != int(float(value)):
            raise ValueError(f"{name} must be an integer, got {value!r}")
        return int(float(value))
    if isinstance(default, float):
        if isinstance(value, bool):
            raise ValueError(f"{name} must be a number, got {value!r}")
        return float(value)
    if isinstance(default, str) and isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a string, got {value!r}")
    if isinstance(default, tuple) and isinstance(value, (list, tuple)):
        if default and len(value) != len(default):
            raise ValueError(f"{name} must have {len(default)} entries, got {len(value)}")
        return tuple(_convert(f"{name}[{i}]", v, default[i] if default else v) for i, v in enumerate(value))
    return value


def config_from_dict(cls: type[T], values: Mapping[str, Any] | None = None, *, what: str | None = None) -> T:
    """Build config class `cls` from a mapping: nested mappings or flat `inner.field` keys for
    nested configs, values converted to the type of each field's default, missing fields at
    their defaults. Unknown keys raise ValueError naming the known ones."""
    if not dataclasses.is_dataclass(cls) or not isinstance(cls, type):
        raise TypeError(f"{cls!r} is not a dataclass type")
    what = what or cls.__name__
    known = {item.name: item for item in dataclasses.fields(cls) if item.init}
    grouped: dict[str, Any] = {}
    for key, value in dict(values or {}).items():
        head, _, rest = str(key).partition(".")
        if head not in known:
            raise ValueError(f"unknown {what} settings ['{key}']; settings are {sorted(known)}")
        if rest:
            inner = grouped.setdefault(head, {})
            if not isinstance(inner, dict):
                raise ValueError(f"{what}.{head} is given both whole and by key")
            inner[rest] = value
        elif isinstance(value, Mapping) and head in grouped:
            grouped[head].update(value)
        else:
            grouped[head] = dict(value) if isinstance(value, Mapping) else value
    converted = {}
    for name, value in grouped.items():
        default = _default_of(known[name])
        if dataclasses.is_dataclass(default) and isinstance(value, Mapping):
            current = {item.name: getattr(default, item.name) for item in dataclasses.fields(default) if item.init}
            nested = config_from_dict(type(default), {**current, **value}, what=f"{what}.{name}")
            converted[name] = nested
        elif isinstance(default, Mapping) and isinstance(value, Mapping):
            names = known[name].metadata.get("names")
            converted[name] = {**default, **(_decode_names(f"{what}.{name}", value, names) if names else value)}
        elif default is MISSING or default is None:
            converted[name] = value
        else:
            converted[name] = _convert(f"{what}.{name}", value, default)
    return cls(**converted)


def config_from_yaml(cls: type[T], path: str | Path, section: str | None = None) -> T:
    """`config_from_dict` of a YAML file's mapping (or of its `section`), e.g. a file of overrides."""
    import yaml

    data = yaml.safe_load(Path(path).read_text()) or {}
    if section is not None:
        data = data.get(section, data)
    if not isinstance(data, Mapping):
        raise ValueError(f"{path}: expected a mapping of settings, got {type(data).__name__}")
    return config_from_dict(cls, data, what=f"{cls.__name__} ({path})")

