"""The library's one error for invalid configuration."""
from __future__ import annotations

from typing import Any


class ConfigError(ValueError):
    """An invalid configuration value. The message names the field, the value given and the
    values allowed; it is raised before anything is compiled. A ``ValueError``, so callers that
    catch that keep working."""


def fail(field: str, value: Any, allowed: str):
    """Raise :class:`ConfigError` for ``field=value`` with what is ``allowed``."""
    raise ConfigError(f"invalid config: {field}={value!r}; allowed: {allowed}")
