"""What the flow tests compare: a run directory's files, a store's artifacts."""

from __future__ import annotations

from pathlib import Path

# rewritten by every run (timings, cache fields), so not compared byte for byte
VOLATILE = ("manifest.json", "report.html")


def run_files(run: Path) -> dict[str, bytes]:
    """Every file of a run directory but the manifest and the report, by relative path."""
    return {p.relative_to(run).as_posix(): p.read_bytes() for p in sorted(run.rglob("*"))
            if p.is_file() and p.name not in VOLATILE}


def store_whole(store: Path) -> int:
    """No temporary file anywhere in the store (``NAME.tmp-<host>-<pid>-<rand>``), and every
    artifact complete — its record present, every file matching its checksum; their number
    (0 for a store not made)."""
    from zvec_core.store import RECORD, ArtifactStore

    if not store.is_dir():
        return 0
    stray = [p for p in store.rglob("*") if ".tmp" in p.name]
    assert not stray, stray
    st = ArtifactStore(str(store))
    folders = [p for p in store.glob("*/*") if p.is_dir()]
    for folder in folders:
        assert (folder / RECORD).is_file() and st.verify(folder.name), folder
    return len(folders)


def artifact_file(folder: Path, name: str) -> Path | None:
    """Where file ``name`` of the artifact in ``folder`` is stored (its record says; None if
    the artifact has no such file)."""
    import json

    from zvec_core.store import RECORD

    rec = json.loads((folder / RECORD).read_text())
    return folder / rec.get("paths", {}).get(name, name) if name in rec["files"] else None
