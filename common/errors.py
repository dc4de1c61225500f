"""Error types shared by every layer.

Two families, after h11: :class:`LocalError` means *we* were asked to do
something impossible (bad config, bad argument from our own caller);
:class:`RemoteError` means data that came from outside (a file, a peer, a
sensor) is malformed.  Entry points turn both into a one-line message and a
non-zero exit code; the agent core counts and drops ``RemoteError`` from
peers and never crashes on it.
"""

from __future__ import annotations


class FleetscanError(Exception):
    """Base of every error fleetscan raises on purpose."""


class LocalError(FleetscanError):
    """The caller asked for something impossible."""


class ConfigError(LocalError, ValueError):
    """A configuration value is missing, out of range or inconsistent."""


class RemoteError(FleetscanError):
    """Data from outside the process is malformed."""


class SceneError(RemoteError):
    """A scene mesh is missing, empty, unreadable or degenerate."""


class InputDataError(RemoteError, ValueError):
    """Sensor data or a file given by the user is malformed (NaN poses, empty lists...)."""


class DecodeError(RemoteError):
    """A message or serialised map block does not decode."""
