"""Project exceptions. Every user-facing failure is a :class:`RealmError` with a one-line message
that names the file or value and what is wrong with it."""

from __future__ import annotations

from pathlib import Path


class RealmError(Exception):
    """Base class of every error realm raises on purpose."""


class SceneFormatError(RealmError):
    """A scene, camera or image file is missing, truncated or malformed."""

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


class ConfigError(RealmError):
    """An option or configuration value is invalid."""


class ModelError(RealmError):
    """A model could not be loaded or a model server could not be used."""


class DeviceError(RealmError):
    """A requested device or backend is not available."""
