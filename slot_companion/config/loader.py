"""Load parameters: packaged defaults <- YAML overlays (in order) <- ``key.path=value`` overrides.

Every failure is a :class:`ConfigError` whose message is one line naming the file, the key path
(or YAML line) and the rule that was broken.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from .schema import Config

DEFAULT_CONFIG_PATH = Path(__file__).with_name("default.yaml")
#: the calibrated sensor model of the bundled SITL camera (``eval calibrate``), applied by every SITL flight
SITL_SENSOR_PATH = Path(__file__).with_name("sitl_sensor.yaml")


def sitl_config_files(paths: Iterable[str | Path] = ()) -> list[str]:
    """The YAML files of a flight of the bundled SITL (``fly``, ``eval``, ``bench --only daemon``): the SITL's
    calibrated sensor model beneath the user's ``paths`` (theirs win)."""
    return [str(SITL_SENSOR_PATH), *(str(p) for p in paths)]


class ConfigError(ValueError):
    """Invalid configuration; ``str(err)`` is a one-line operator message: line breaks (a YAML parser's
    position lines) become spaces, other unprintable characters (in a key, say) are escaped."""

    def __init__(self, message: str) -> None:
        one_line = re.sub(r"\s*\n\s*", " ", str(message))
        super().__init__("".join(c if c.isprintable() else repr(c)[1:-1] for c in one_line))


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``1e-3`` as a float (YAML 1.2), and rejects duplicate keys."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: set = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r}", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def parse_yaml(text: str, source: str) -> Any:
    """Parse YAML text; errors name ``source`` and the line."""
    try:
        return yaml.load(text, Loader=_Loader)  # noqa: S506 - SafeLoader subclass
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "unknown position"
        raise ConfigError(f"{source}: YAML syntax error at {where}: {exc.problem or exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: YAML error: {exc}") from None


def read_yaml_mapping(path: str | Path) -> dict:
    """Read one YAML file that must hold a non-empty mapping at its top."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    data = parse_yaml(text, str(path))
    if data is None:
        raise ConfigError(f"{path}: file is empty; expected a mapping of parameter groups")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    return data


def deep_merge(base: Mapping, overlay: Mapping, path: str = "") -> dict:
    """Merge ``overlay`` into a copy of ``base``; mappings merge, anything else replaces."""
    out = dict(base)
    for key, value in overlay.items():
        if not isinstance(key, str):
            raise ConfigError(f"{path}{key!r}: keys must be strings")
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value, f"{path}{key}.")
        else:
            out[key] = value
    return out


def parse_override(text: str) -> dict:
    """``"ot_mpc.w_p=0"`` -> ``{"ot_mpc": {"w_p": 0}}``; the value is parsed as YAML."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text!r}: expected KEY.PATH=VALUE")
    value = parse_yaml(raw, f"--set {key}")
    out: dict = {}
    node = out
    parts = key.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return out


def _tuplify(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_tuplify(v) for v in value)
    if isinstance(value, dict):
        return {k: _tuplify(v) for k, v in value.items()}
    return value


def _describe(error: dict) -> str:
    loc = ".".join(str(p) for p in error["loc"]) or "(top level)"
    kind = error["type"]
    if kind == "extra_forbidden":
        return f"{loc}: unknown key"
    if kind == "missing":
        return f"{loc}: required key is missing"
    got = error.get("input")
    if kind in ("model_type", "dict_type"):
        return f"{loc}: expected a mapping, got {'a list' if isinstance(got, tuple) else repr(got)}"
    msg = error["msg"].removeprefix("Value error, ")
    if kind != "value_error" and not isinstance(got, (dict, tuple)):
        msg = f"{msg} (got {got!r})"
    return f"{loc}: {msg}"


def validate(data: Mapping, source: str = "config") -> Config:
    """Validate a merged mapping into a frozen :class:`Config`."""
    try:
        return Config.model_validate(_tuplify(dict(data)), strict=True)
    except ValidationError as exc:
        errors = exc.errors()
        more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
        raise ConfigError(f"{source}: {_describe(errors[0])}{more}") from None


def load_config(paths: Iterable[str | Path] = (), overrides: Iterable[str] = ()) -> Config:
    """Defaults, then each file in ``paths``, then each ``KEY.PATH=VALUE`` in ``overrides``.

    Each layer is validated as it is applied, so an error names the layer that caused it.
    """
    data = read_yaml_mapping(DEFAULT_CONFIG_PATH)
    config = validate(data, str(DEFAULT_CONFIG_PATH))
    layers = [(str(p), lambda p=p: read_yaml_mapping(p)) for p in paths]
    layers += [(f"--set {t.partition('=')[0].strip()}", lambda t=t: parse_override(t)) for t in overrides]
    for source, read in layers:
        data = deep_merge(data, read())
        config = validate(data, source)
    return config
