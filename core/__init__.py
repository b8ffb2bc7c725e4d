"""Shared, dependency-free pieces: the exception root and on-disk trial formats."""

from bucketfill.core.errors import (
    BucketfillError,
    BundleError,
    DeviceError,
    InputError,
    ModelFitError,
    ServiceError,
    WorldError,
)

__all__ = [
    "BucketfillError",
    "BundleError",
    "DeviceError",
    "InputError",
    "ModelFitError",
    "ServiceError",
    "WorldError",
]
