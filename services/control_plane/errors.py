"""The root exception of the control plane and the errors it raises on purpose."""

from __future__ import annotations

from orthosis_services.bus.errors import ServiceError


class ControlPlaneError(ServiceError):
    """Root of every error the control plane raises on purpose."""


class InsecureSecretError(ControlPlaneError):
    """A token is empty or a placeholder while not in development mode."""


class TokenFileError(ControlPlaneError):
    """The tokens file or ``ORTHOSIS_CONTROL_PLANE_TOKENS`` cannot be read or parsed."""


class UnknownDeviceError(ControlPlaneError):
    """No service serves this device on the bus and no setting names it."""


class NotAcknowledgedError(ControlPlaneError, TimeoutError):
    """The pipeline did not confirm a change (config or model) before the deadline."""


class SnapshotNotFoundError(ControlPlaneError):
    """No snapshot has this id."""


class CorruptSnapshotError(ControlPlaneError):
    """A stored snapshot's model data fails validation on load."""


class ModelUnavailableError(ControlPlaneError):
    """No service of the device answered with its current model."""


class ChangeRejectedError(ControlPlaneError):
    """The pipeline refused a change (e.g. a model of another lineage); the text says why."""


class PublishFailedError(ControlPlaneError):
    """The bus refused a message the control plane had to publish (the session closing)."""


class DatabaseUnavailableError(ControlPlaneError):
    """The database refused an operation (locked, read-only, failing); nothing was changed."""


class DatabaseLockedError(DatabaseUnavailableError):
    """Another process or connection holds the database longer than the busy timeout."""


class DatabaseReadOnlyError(DatabaseUnavailableError):
    """The database file or its filesystem is read-only: it can be read, not changed."""
