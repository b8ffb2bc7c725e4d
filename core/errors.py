"""The one exception root of bucketfill and its families.

Every error raised on purpose by bucketfill code derives from :class:`BucketfillError`, so callers
(the CLI, the service's exception handlers) can map them in one place. Never ``assert`` on user
input: raise :class:`InputError` with a message that names the offending field.
"""

from __future__ import annotations


class BucketfillError(Exception):
    """Root of every bucketfill error. ``field`` names the offending input, when there is one."""

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field

    def __reduce__(self) -> tuple[object, ...]:
        # pickled with its field (the service's decision processes send errors back); a
        # subclass with more state pickles its ``__dict__`` too
        return (_rebuild, (type(self), self.message, self.field), self.__dict__)


def _rebuild(cls: type[BucketfillError], message: str, field: str | None) -> BucketfillError:
    err = cls.__new__(cls)
    BucketfillError.__init__(err, message, field=field)
    return err


class InputError(BucketfillError, ValueError):
    """Malformed or out-of-range input (NaN, wrong shape, out of bounds, ...)."""


class ModelFitError(BucketfillError, RuntimeError):
    """A model fit failed numerically (non-finite bound, failed Cholesky, ...)."""


class BundleError(BucketfillError):
    """A model bundle on disk is missing, truncated, edited, or of another schema."""


class WorldError(BucketfillError):
    """The simulated world refused a command (out of workspace, collision, ...)."""


class DeviceError(BucketfillError, RuntimeError):
    """A camera or robot failed: unreachable, timed out, protective stop, ..."""


class ServiceError(BucketfillError, RuntimeError):
    """The model service could not be reached or answered outside its contract."""


class WorkCancelled(BucketfillError, RuntimeError):
    """Work stopped before it finished because its caller asked it to (a passed deadline)."""
