"""The errors a user can cause or meet. The CLI prints any `EnrollError` as one line and exits 1.

Anything else escaping to the CLI is a bug in enroll and keeps its traceback.
"""

from __future__ import annotations


class EnrollError(Exception):
    """A problem the user can fix: bad input, missing hardware, a full disk."""


class InvalidInputError(EnrollError):
    """A name, path or option the user gave is not acceptable."""


class DeviceError(EnrollError):
    """A device could not be used."""


class DeviceNotFoundError(DeviceError):
    """No such device is connected (or the port does not exist)."""


class DeviceBusyError(DeviceError):
    """The device exists but another process holds it."""


class DeviceTimeoutError(DeviceError):
    """The device stopped answering, or did not reach its goal in time."""


class DeviceDisconnectedError(DeviceError):
    """The device went away while in use."""


class MissingExtraError(EnrollError):
    """An optional SDK is not installed; the message names the pip extra that brings it."""

    def __init__(self, module: str, extra: str, alternative: str = "") -> None:
        super().__init__(
            f"the Python package '{module}' is not installed; "
            f"install it with: pip install 'enroll[{extra}]'"
            + (f" ({alternative})" if alternative else "")
        )
        self.module = module
        self.extra = extra


class StorageError(EnrollError):
    """A capture could not be written or read (full disk, existing data, corrupt files)."""


class BusyError(StorageError):
    """Another enroll run is writing the same folder (its lock is held); the message names it."""
