"""Strict loading of hand-edited YAML files into dataclasses, with one-line `file:line: field: problem`
errors. Generic infrastructure: it imports none of our packages, so every package may use it (rig
configs in app/, processing configs in trainer/, the uploader's to come)."""
from yamlconfig.errors import ConfigError, ConfigValueError
from yamlconfig.loader import field_line, load_yaml_dataclass

__all__ = ["ConfigError", "ConfigValueError", "field_line", "load_yaml_dataclass"]
