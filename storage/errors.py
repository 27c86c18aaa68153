"""Errors of the dataset writer, reader and fsck: every one is a ``DatasetError`` with a plain reason."""

from __future__ import annotations

import errno


class DatasetError(Exception):
    """Something about a dataset or a frame is wrong; the message says what and where."""


class NotADatasetError(DatasetError):
    """The root is neither a Reflex Station nor a LeRobot v3.0 dataset (nor an empty directory)."""


class UnsupportedVersionError(NotADatasetError):
    """A LeRobot dataset of another codebase version (v2.1 must be converted first)."""


class FeatureMismatchError(DatasetError):
    """The features asked for differ from the dataset's own."""


class FrameError(DatasetError):
    """A frame given to ``add_frame`` lacks a feature or has the wrong shape or dtype."""


class NotRecordingError(DatasetError):
    """A frame or save arrived while no episode is in progress (or one already is)."""


class EncoderError(DatasetError):
    """A background video encoder failed; the episode cannot be saved as recorded."""


class EpisodeIndexError(DatasetError, IndexError):
    """An episode index that the dataset does not have (never a reason to touch other episodes)."""


class StorageError(DatasetError):
    """The file system refused: no space, no permission, read-only, or another OS error."""


class DiskFullError(StorageError):
    """No space (or quota, or file-size limit) left to write the episode."""


class UnwritableError(StorageError):
    """The dataset directory cannot be written (permission or read-only file system)."""


class DatasetLockedError(DatasetError):
    """Another writer or repair holds the dataset's lock."""


class NeedsRepairError(DatasetError):
    """A previous run was interrupted; ``reflex-station fsck DATASET --repair`` must run first."""


_FULL = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}
_UNWRITABLE = {errno.EACCES, errno.EPERM, errno.EROFS}


def storage_error(exc: OSError, what: str) -> StorageError:
    """Classify an ``OSError`` raised while doing ``what`` into the matching ``StorageError``."""
    reason = f"{what}: {exc.strerror or exc}"
    if exc.errno in _FULL:
        return DiskFullError(f"{reason} (disk full or file-size limit)")
    if exc.errno in _UNWRITABLE:
        return UnwritableError(f"{reason} (directory not writable)")
    return StorageError(reason)
