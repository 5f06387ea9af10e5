"""Helpers shared by the format readers and writers: checked opening, atomic writes."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator

import numpy as np

from .. import interrupt
from ..cloud import PointCloud
from ..errors import (
    EmptyCloudError,
    FileAccessError,
    InvalidCoordinatesError,
)


def check_readable(path: Path) -> int:
    """Raise :class:`FileAccessError` unless ``path`` is a readable file; return its size."""
    try:
        if not path.exists():
            raise FileAccessError("no such file", path)
        if path.is_dir():
            raise FileAccessError("is a directory, expected a point-cloud file", path)
        with open(path, "rb") as f:
            f.read(1)
        return path.stat().st_size
    except PermissionError:
        raise FileAccessError("permission denied: cannot read the file", path) from None
    except OSError as exc:
        raise FileAccessError(f"cannot read the file ({exc.strerror})", path) from None


def read_head(path: Path, n: int) -> bytes:
    """First ``n`` bytes of a file (fewer if the file is shorter)."""
    try:
        with open(path, "rb") as f:
            return f.read(n)
    except PermissionError:
        raise FileAccessError("permission denied: cannot read the file", path) from None


def validate_cloud(cloud: PointCloud, path: Path) -> PointCloud:
    """Reject clouds with zero points or with no finite point, naming the file; drop the
    points with a NaN or infinite coordinate from the others, and count them in
    ``meta["dropped_non_finite"]`` (a run's manifest reports it). The kept points are
    renumbered from 0 (``index``): downstream stages address the scan by row."""
    n = len(cloud)
    if n == 0:
        raise EmptyCloudError("the file holds zero points", path)
    bad = ~np.isfinite(cloud.xyz).all(axis=1)
    n_bad = int(np.count_nonzero(bad))
    if n_bad == n:
        raise InvalidCoordinatesError(
            f"all {n} points have NaN or infinite coordinates", path
        )
    if n_bad:
        keep = ~bad
        cloud = PointCloud(cloud.xyz[keep], origin=cloud.origin,
                           attributes={k: v[keep] for k, v in cloud.attributes.items()},
                           meta={**cloud.meta, "dropped_non_finite": n_bad})
    return cloud


@contextlib.contextmanager
def atomic_write(path: Path) -> Iterator[IO[bytes]]:
    """Open a temporary file beside ``path``; on success rename it over ``path``.

    A failure while writing leaves no partial file behind and the old ``path`` (if any)
    untouched: readers see either the old file or the new one, never half of one.
    """
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise FileAccessError("the output folder does not exist", path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    except PermissionError:
        raise FileAccessError("permission denied: cannot write here", path) from None
    try:
        with interrupt.temporary(tmp), os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise

