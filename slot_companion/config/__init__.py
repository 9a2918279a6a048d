"""Typed, validated parameters loaded from YAML: the one place for defaults (``default.yaml``)."""

from .loader import (
    DEFAULT_CONFIG_PATH,
    SITL_SENSOR_PATH,
    ConfigError,
    deep_merge,
    load_config,
    parse_yaml,
    read_yaml_mapping,
    sitl_config_files,
)
from .schema import Config

__all__ = [
    "DEFAULT_CONFIG_PATH", "SITL_SENSOR_PATH", "Config", "ConfigError", "deep_merge", "load_config", "parse_yaml",
    "read_yaml_mapping", "sitl_config_files",
]
