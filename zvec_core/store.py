"""Content-addressed artifact store (DESIGN.md "Caching and orchestration").

An artifact is a folder ``<root>/<key[:2]>/<key>/`` of files plus ``_artifact.json`` listing
each file's SHA-256. The key of an artifact is the hash of what made it — input keys,
stage name, stage config, stage code version (:func:`artifact_key`); a scan's key is the
hash of its bytes. Writes are atomic (temporary name, then rename; the record last), so a
reader sees a complete artifact or none. :meth:`ArtifactStore.verify` re-hashes the files:
an artifact whose file is missing or whose checksum is wrong is recomputed, never trusted.

Each file is stored under a name that starts with its own checksum
(``<sha256[:16]>-<name>``, the record maps name → stored name), and a stored file is never
overwritten with other bytes. Two writers of one artifact at once (two runs of a scan
sharing a store, in two processes or on two machines) may make different bytes — a
preprocessing record holds its timings, a GPU completion is not bit-reproducible — and with
plain names the one's files could end under the other's record: its checksums then fail and
the artifact is lost. Here each record names only its own writer's files, and whichever
record is written last is a whole artifact (the other's files stay, unreferenced). Records
written before this layout (no ``paths``) name their files plainly and are read as before.

The root is a local folder by default or any fsspec URL (``s3://bucket/zvec``,
``gcs://…``, ``file:///mnt/shared``) so that workers on other machines read the same
artifacts.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import socket
import uuid
from pathlib import Path

import numpy as np

from . import interrupt
from .cloud import PointCloud

RECORD = "_artifact.json"
# temporary names carry this host and the writing process: ``NAME.tmp-<host>-<pid>-<rand>``,
# so that a later writer of the artifact can tell one left by a killed process (kill -9 runs
# no clean-up) from one that a live writer, here or on another machine, is still writing
_HOST = hashlib.sha256(socket.gethostname().encode()).hexdigest()[:6]
_TEMP = re.compile(r"\.tmp-([0-9a-f]{6})-(\d+)-[0-9a-f]{8}$")


def _temp_name(path: str) -> str:
    return f"{path}.tmp-{_HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def default_store() -> str:
    """``$ZVEC_STORE``, else the per-user cache folder ``~/.cache/zvec/store``."""
    return os.environ.get("ZVEC_STORE") or str(
        Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "zvec" / "store")


def artifact_key(stage: str, version: str, config: dict | None = None, *inputs: str) -> str:
    """SHA-256 of (stage, code version, canonical JSON of the config, input keys)."""
    doc = json.dumps({"stage": stage, "version": version, "config": config or {},
                      "inputs": list(inputs)}, sort_keys=True, default=str)
    return hashlib.sha256(doc.encode()).hexdigest()


def bytes_key(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class ArtifactStore:
    """Artifacts under ``root`` (a path or fsspec URL)."""

    def __init__(self, root: str | os.PathLike):
        import fsspec

        root = str(root)
        self.fs, self.root = fsspec.core.url_to_fs(root)
        self.url = root
        self.fs.makedirs(self.root, exist_ok=True)

    def _dir(self, key: str) -> str:
        return f"{self.root}/{key[:2]}/{key}"

    def path(self, key: str, name: str, record: dict | None = None) -> str:
        """Where file ``name`` of artifact ``key`` is stored (read from its record, or
        ``record`` if given; the plain name for a record without ``paths`` or none)."""
        rec = record if record is not None else self.record(key)
        return f"{self._dir(key)}/{(rec or {}).get('paths', {}).get(name, name)}"

    # ----------------------------------------------------------------- write
    def _sweep(self, d: str) -> None:
        """Remove the temporary files in artifact folder ``d`` that a process of this host
        which no longer runs left there (killed mid-write); others' are left alone."""
        try:
            entries = self.fs.ls(d, detail=False)
        except FileNotFoundError:
            return
        for entry in entries:
            m = _TEMP.search(str(entry))
            if m and m[1] == _HOST and not interrupt.alive(int(m[2])):
                try:
                    self.fs.rm(entry)
                except FileNotFoundError:
                    pass

    def _folder(self, key: str) -> str:
        """Artifact ``key``'s folder, made, and swept of a killed writer's temporaries."""
        d = self._dir(key)
        self.fs.makedirs(d, exist_ok=True)
        self._sweep(d)
        return d

    def put(self, key: str, files: dict[str, bytes], meta: dict | None = None) -> str:
        """Store ``files`` (name → bytes) as artifact ``key`` atomically; returns ``key``."""
        d = self._folder(key)
        sums, paths = {}, {}
        for name, data in files.items():
            sums[name] = hashlib.sha256(data).hexdigest()
            paths[name] = _stored_name(name, sums[name])
            self._atomic(f"{d}/{paths[name]}", data)
        record = {"key": key, "files": sums, "paths": paths, "meta": meta or {}}
        self._atomic(f"{d}/{RECORD}", json.dumps(record, indent=1, default=str).encode())
        return key

    def put_files(self, key: str, files: dict[str, str | os.PathLike], meta: dict | None = None) -> str:
        """Store local files (relative name → path, names may hold "/") as artifact ``key``,
        streamed (a scene of hundreds of MB is never held in memory); returns ``key``."""
        d = self._folder(key)
        sums, names, paths = {}, {}, {}
        for i, (rel, local) in enumerate(sorted(files.items())):
            name = f"f{i:05d}"
            sums[name], names[name] = _file_sha256(local), rel
            paths[name] = _stored_name(name, sums[name])
            tmp = _temp_name(f"{d}/{paths[name]}")
            with interrupt.temporary(tmp, self.fs):
                self.fs.put_file(str(local), tmp)
                self.fs.mv(tmp, f"{d}/{paths[name]}")
        record = {"key": key, "files": sums, "names": names, "paths": paths, "meta": meta or {}}
        self._atomic(f"{d}/{RECORD}", json.dumps(record, indent=1, default=str).encode())
        return key

    def get_files(self, key: str, dest: str | os.PathLike) -> dict[str, Path]:
        """Copy artifact ``key``'s files (stored by :meth:`put_files`) under ``dest``, each
        written atomically; returns relative name → path. Verify the artifact first."""
        rec = self.record(key) or {}
        out = {}
        for name, rel in rec.get("names", {}).items():
            target = Path(dest) / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = target.with_name(f".{target.name}.tmp-{uuid.uuid4().hex[:8]}")
            try:
                with interrupt.temporary(tmp):
                    self.fs.get_file(self.path(key, name, rec), str(tmp))
                    os.replace(tmp, target)
            finally:
                if tmp.exists():
                    tmp.unlink()
            out[rel] = target
        return out

    def _atomic(self, path: str, data: bytes) -> None:
        tmp = _temp_name(path)
        with interrupt.temporary(tmp, self.fs):
            with self.fs.open(tmp, "wb") as f:
                f.write(data)
            self.fs.mv(tmp, path)

    def put_cloud(self, key: str, cloud: PointCloud, *, extra: dict[str, bytes] | None = None,
                  meta: dict | None = None) -> str:
        import pyarrow.parquet as pq

        from .io import cloud_to_table

        buf = io.BytesIO()
        pq.write_table(cloud_to_table(cloud), buf, compression="zstd")
        return self.put(key, {"cloud.parquet": buf.getvalue(), **(extra or {})}, meta)

    # ----------------------------------------------------------------- read
    def record(self, key: str) -> dict | None:
        try:
            with self.fs.open(f"{self._dir(key)}/{RECORD}", "rb") as f:
                return json.loads(f.read())
        except (FileNotFoundError, json.JSONDecodeError, OSError):
            return None

    def verify(self, key: str) -> bool:
        """True if the artifact's record exists and every file matches its checksum."""
        rec = self.record(key)
        if not rec:
            return False
        for name, digest in rec["files"].items():
            try:
                h = hashlib.sha256()
                with self.fs.open(self.path(key, name, rec), "rb") as f:
                    while block := f.read(1 << 22):
                        h.update(block)
                if h.hexdigest() != digest:
                    return False
            except (FileNotFoundError, OSError):
                return False
        return True

    def get_bytes(self, key: str, name: str) -> bytes:
        with self.fs.open(self.path(key, name), "rb") as f:
            return f.read()

    def get_json(self, key: str, name: str) -> dict:
        return json.loads(self.get_bytes(key, name))

    def get_cloud(self, key: str, name: str = "cloud.parquet") -> PointCloud:
        import pyarrow.parquet as pq

        from .io import table_to_cloud

        return table_to_cloud(pq.read_table(io.BytesIO(self.get_bytes(key, name))))

    def get_array(self, key: str, name: str) -> np.ndarray:
        return np.load(io.BytesIO(self.get_bytes(key, name)), allow_pickle=False)

    def meta(self, key: str) -> dict:
        rec = self.record(key)
        return rec["meta"] if rec else {}


def _stored_name(name: str, digest: str) -> str:
    """The name file ``name`` with checksum ``digest`` is stored under (see the module's
    docstring): equal bytes share it, other bytes never overwrite it."""
    return f"{digest[:16]}-{name}"


def _file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 22):
            h.update(block)
    return h.hexdigest()


def json_bytes(doc: dict) -> bytes:
    return json.dumps(doc, indent=1, sort_keys=True, default=_default).encode()


def array_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(arr), allow_pickle=False)
    return buf.getvalue()


def _default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)
