"""The error a configuration section's own check raises: flightd's config loader reads its
``field_name`` to report the key and its YAML line (``flightd.config``)."""

from __future__ import annotations


class SettingError(ValueError):
    """A setting out of range; ``field_name`` names it within its section."""

    def __init__(self, message: str, field_name: str) -> None:
        super().__init__(message)
        self.field_name = field_name
