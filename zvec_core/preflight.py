"""Preflight: everything a run needs that can be known before its first stage, checked in
seconds and without writing anything.

``zvec run`` calls it before a Prefect server starts, the scan flow calls it as its first
step on a worker, and ``zvec check`` calls it alone and prints what it verified. Each
check raises a :class:`~zvec_core.errors.ZvecError` whose one-line message says what is
wrong and what to do; :func:`preflight` returns the validated run config and the rows of
what passed.

Checks, in order: the settings (TOML, JSON or YAML; unknown keys and wrong types refused
with the key named); the scan (exists, readable, a known format, a header that its size
does not contradict, enough points for a floor — header only, no points read); memory
for that many points; the output folder (a folder or creatable, writable, not a file, not
someone else's files, not in use by another run); the artifact store (its fsspec driver
installed, reachable and writable — a small probe object, removed again); the chosen
backends' model weights (present locally, looked up offline) and device.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from .config import RunConfig, load_config, read_config_file
from .errors import ConfigError, FileAccessError, InputError, ModelUnavailableError
from .interrupt import is_temporary

#: peak resident bytes per input point of a whole run (README "Pipeline speed": 10 M points
#: in 2.83 GB), with a margin
BYTES_PER_POINT = 300
#: how long a remote store may take to answer the probe (with the imports, a refusal stays
#: under the 5 s the preflight is allowed)
STORE_TIMEOUT_S = 3.5
#: fsspec protocol → the extra that installs its driver (pyproject.toml)
STORE_EXTRAS = {"s3": "s3", "s3a": "s3", "gs": "gcs", "gcs": "gcs", "az": "azure",
                "abfs": "azure", "abfss": "azure"}


@dataclass(frozen=True)
class Check:
    """One verified fact, as ``zvec check`` prints it."""

    name: str
    detail: str
    seconds: float = 0.0
    points: int | None = None  # the scan's, on its row


def preflight(scan: str | os.PathLike, out: str | os.PathLike | None = None,
              config: str | os.PathLike | dict | None = None, store: str | None = None,
              *, overrides: dict | None = None) -> tuple[RunConfig, list[Check]]:
    """Run every check; the first that fails raises. Returns the run config and the rows.

    Parameters
    ----------
    scan : path
        The scan a run would read.
    out : path, optional
        The run directory it would write (not checked when None).
    config : path or dict, optional
        A settings file, or the settings themselves (a deployment's parameter).
    store : str, optional
        Artifact store folder or fsspec URL (not checked when None).
    overrides : dict, optional
        ``{"segment": {"backend": ...}, ...}`` from command-line options, merged over the file.
    """
    rows: list[Check] = []

    def timed(fn, *args):
        t0 = time.perf_counter()
        result = fn(*args)
        dt = time.perf_counter() - t0
        for r in result if isinstance(result, list) else [result]:
            rows.append(Check(r.name, r.detail, round(dt, 3), r.points))
        return result

    cfg_holder: list[RunConfig] = []

    def settings():
        cfg, where = check_config(config, overrides)
        cfg_holder.append(cfg)
        return Check("settings", where)

    timed(settings)
    cfg = cfg_holder[0]
    found = timed(check_scan, Path(scan), cfg)
    timed(check_memory, found.points)
    if out is not None:
        timed(check_out, Path(out))
    if store is not None:
        timed(check_store, str(store))
    timed(check_models, cfg)
    return cfg, rows


# ------------------------------------------------------------------------------ settings

def check_config(config, overrides: dict | None = None) -> tuple[RunConfig, str]:
    """The validated run config, and where it came from."""
    if config is None:
        data, where = {}, "defaults"
    elif isinstance(config, dict):
        data, where = dict(config), "given as a parameter"
    else:
        data, where = read_config_file(config), str(config)
    for section, values in (overrides or {}).items():
        if isinstance(values, dict):
            merged = dict(data.get(section) or {})
            merged.update(values)
            data[section] = merged
        else:
            data[section] = values
    try:
        cfg = load_config(RunConfig, data)
    except ConfigError as exc:
        if isinstance(config, (str, os.PathLike)):
            raise ConfigError(f"{config}: {exc}") from None
        raise
    return cfg, f"{where} (segmenter {cfg.segment.backend}, completer {cfg.complete.backend})"


# ---------------------------------------------------------------------------------- scan

def check_scan(scan: Path, cfg: RunConfig) -> Check:
    """Format and point count from the header; too few points for a floor is refused."""
    from .io import probe_file

    p = probe_file(scan)
    need = cfg.preprocess.planes.min_points
    if p.points < need:
        raise InputError(f"too few points to fit a floor: {p.points:,} (at least {need} needed)",
                         scan)
    return Check("scan", f"{p.points:,} points, {p.format} ({p.detail})", points=p.points)


def total_memory() -> int:
    """Bytes of memory this process may use: physical memory, or the cgroup's limit."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    with contextlib.suppress(OSError, ValueError):
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit.isdigit():
            total = min(total, int(limit))
    return total


def check_memory(points: int) -> Check:
    need, have = points * BYTES_PER_POINT, total_memory()

    def size(b):
        return f"{b / 2**30:.1f} GiB" if b >= 2**30 else f"{b / 2**20:.0f} MiB"

    if need > have:
        raise InputError(f"a scan of {points:,} points needs about {size(need)} of memory and "
                         f"this machine has {size(have)}: split it into tiles or run it on a "
                         "larger worker")
    return Check("memory", f"about {size(need)} needed of {size(have)}")


# ------------------------------------------------------------------------------- out dir

# a run directory, or one that a stopped run was writing (tasks/outputs.py marks it)
_OURS = ("manifest.json", ".zvec-outputs.json", "INCOMPLETE")


def check_out(out: Path) -> Check:
    """OUT is a folder we may write (or create), holds no one else's files, is not in use."""
    from .runlock import holder

    if out.exists() and not out.is_dir():
        raise FileAccessError("is a file, not a folder: choose another --out", out)
    if out.is_dir():
        # a stopped run's leftovers are not someone else's files: empty folders, and
        # temporary files of ours (the next run sweeps them)
        entries = [p.name for p in out.iterdir()
                   if not is_temporary(p.name) and not (p.is_dir() and not any(p.iterdir()))]
        if entries and not any(n in entries for n in _OURS):
            raise FileAccessError(
                f"holds {len(entries)} other files and no ZVeC run: choose an empty or new folder",
                out)
        _probe_writable(out, out)
        state = ("a stopped run's folder (replaced)" if "INCOMPLETE" in entries else
                 "an earlier run's folder (replaced)" if entries else "empty folder")
    else:
        parent = _existing_parent(out)
        if not parent.is_dir():
            raise FileAccessError(f"cannot be created: {parent} is a file", out)
        _probe_writable(parent, out)
        state = f"new folder (in {parent})"
    pid = holder(out)
    if pid is not None:
        raise FileAccessError(f"in use by another run (pid {pid}); wait for it or choose "
                              "another --out", out)
    return Check("output folder", f"{out}: {state}, writable")


def _existing_parent(path: Path) -> Path:
    p = path.absolute()
    while not p.exists():
        p = p.parent
    return p


def _probe_writable(folder: Path, named: Path) -> None:
    """Create and remove a temporary file in ``folder`` (access bits do not bind root)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".zvec-probe-", dir=folder)
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise FileAccessError(f"not writable ({exc.strerror or exc})", named) from None


# --------------------------------------------------------------------------------- store

def check_store(url: str) -> Check:
    """The store's fsspec driver is installed, and a probe object can be written and removed."""
    import fsspec

    protocol = fsspec.core.split_protocol(url)[0] or "file"
    try:
        fsspec.get_filesystem_class(protocol)
    except ImportError as exc:
        extra = STORE_EXTRAS.get(protocol)
        how = f"pip install 'zvec[{extra}]'" if extra else str(exc)
        raise FileAccessError(f"the store's {protocol}:// driver is not installed ({how})",
                              url) from None
    except ValueError:
        raise FileAccessError(f"unknown store protocol {protocol!r} (a folder, file://, s3://, "
                              "gs://, …)", url) from None
    if protocol in ("file", "local"):
        root = Path(fsspec.core.strip_protocol(url) if "://" in url else url).expanduser()
        if root.exists() and not root.is_dir():
            raise FileAccessError("the store is a file, not a folder: choose another --store",
                                  url)
        parent = root if root.is_dir() else _existing_parent(root)
        if not parent.is_dir():
            raise FileAccessError(f"the store cannot be created: {parent} is a file", url)
        _probe_writable(parent, Path(url))
        return Check("store", f"{url} (local, writable)")
    error: list[BaseException] = []

    def probe():
        try:
            fs, root = fsspec.core.url_to_fs(url)
            name = f"{root.rstrip('/')}/.zvec-probe-{uuid.uuid4().hex}"
            fs.pipe_file(name, b"zvec preflight probe")
            fs.rm_file(name)
        except BaseException as exc:  # noqa: BLE001  (any failure is the answer)
            error.append(exc)

    t = threading.Thread(target=probe, daemon=True)
    t.start()
    t.join(STORE_TIMEOUT_S)
    if t.is_alive():
        raise FileAccessError(f"the store did not answer within {STORE_TIMEOUT_S:g} s "
                              "(network, endpoint or credentials?)", url)
    if error:
        first = str(error[0]).strip().splitlines()
        raise FileAccessError(f"cannot write to the store ({type(error[0]).__name__}: "
                              f"{first[0][:160] if first else ''})", url)
    return Check("store", f"{url} ({protocol}, reachable, writable)")


# -------------------------------------------------------------------------------- models

def check_models(cfg: RunConfig) -> list[Check]:
    rows = [Check("segmenter", cfg.segment.backend + (" (CPU, no weights)"
                                                       if cfg.segment.backend == "classical" else ""))]
    if cfg.segment.backend == "sam3":
        rows = [sam3_weights(cfg.segment.sam3), torch_device(cfg.segment.sam3.device, "segment.sam3.device")]
    if cfg.complete.backend == "genpc" and cfg.fanout == "gpu-pool":
        # the vehicles are completed on the GPU pool's workers, which check their own GPU
        # and weights when their batch starts (flows.scan.complete_vehicles_flow)
        rows.append(Check("completer", "genpc (GPU and weights checked by the GPU pool's worker)"))
    elif cfg.complete.backend == "genpc":
        rows.extend(genpc_ready(cfg.complete.genpc))
    else:
        rows.append(Check("completer", cfg.complete.backend + (" (CPU, no weights)"
                                                                if cfg.complete.backend == "prior" else "")))
    return rows


def genpc_models(genpc_cfg) -> list[tuple[str, str, tuple[str, ...]]]:
    """(what, model id or folder, config files) of each model the genpc completer loads."""
    img, shape = genpc_cfg.image, genpc_cfg.shape
    rows = [("SDXL", img.model, ("model_index.json",)),
            ("depth ControlNet", img.controlnet, ("config.json",))]
    if img.vae:
        rows.append(("VAE", img.vae, ("config.json",)))
    rows.append(("Shap-E", shape.model, ("model_index.json",)))
    return rows


def genpc_ready(genpc_cfg) -> list[Check]:
    """The genpc completer's GPU and weights, looked up offline; everything missing is
    named in one line."""
    import torch

    for mod in ("diffusers", "transformers"):
        if importlib.util.find_spec(mod) is None:
            raise ModelUnavailableError(f"the genpc completer needs {mod}: pip install 'zvec[genpc]'")
    if genpc_cfg.offload != "none" and importlib.util.find_spec("accelerate") is None:
        raise ModelUnavailableError("complete.genpc.offload needs accelerate: pip install 'zvec[genpc]'")
    missing, rows = [], []
    device = genpc_cfg.device
    if device == "auto" and not torch.cuda.is_available():
        missing.append("a GPU (torch sees none; run on the GPU pool, or set complete.genpc.device = 'cpu')")
    elif device.startswith("cuda") and not torch.cuda.is_available():
        missing.append(f"a GPU (complete.genpc.device is {device!r} but torch sees none)")
    else:
        name = torch.cuda.get_device_name(0) if device != "cpu" else "cpu (hours per vehicle with the real models)"
        rows.append(Check("device", name))
    absent = []
    for what, model, configs in genpc_models(genpc_cfg):
        where = local_weights(model, configs)
        if where is None and not genpc_cfg.download:
            absent.append(model)
        else:
            rows.append(Check(f"genpc {what}", f"{model}: {where or 'not cached, download allowed'}"))
    if absent:
        missing.append(f"weights of {', '.join(absent)} (looked in {hf_cache_dir()} and as folders: run "
                       "`zvec models fetch genpc` where there is internet, or set the complete.genpc "
                       "model settings to folders holding them)")
    if missing:
        raise ModelUnavailableError("the genpc completer cannot run here: it needs " + "; and ".join(missing))
    return [Check("completer", "genpc"), *rows]


def sam3_weights(sam3_cfg) -> Check:
    """SAM 3's files where transformers would load them from, without the network."""
    if importlib.util.find_spec("transformers") is None:
        raise ModelUnavailableError("the sam3 segmenter needs transformers: pip install 'zvec[sam3]'")
    where = local_weights(sam3_cfg.model, ("config.json", "processor_config.json"))
    if where is None:
        if sam3_cfg.download:
            return Check("sam3 weights", f"{sam3_cfg.model}: not cached, download allowed "
                         "(segment.sam3.download)")
        raise ModelUnavailableError(
            f"SAM 3 weights {sam3_cfg.model!r} are not on this machine (looked in "
            f"{hf_cache_dir()} and as a folder): run `zvec models fetch sam3` where there is "
            "internet (gated: accept the licence on huggingface.co and log in first), or set "
            "segment.sam3.model to a folder holding them")
    return Check("sam3 weights", f"{sam3_cfg.model}: {where}")


def hf_cache_dir() -> str:
    try:
        from huggingface_hub import constants

        return str(constants.HF_HUB_CACHE)
    except Exception:  # pragma: no cover - huggingface_hub comes with transformers
        return "~/.cache/huggingface/hub"


def local_weights(model: str, configs: tuple[str, ...]) -> str | None:
    """Where ``model`` (a folder or a Hub id) has a config and safetensors weights on this
    machine, or None. Looks only at the disk (``local_files_only``)."""
    folder = Path(model).expanduser()
    if folder.is_dir():
        has_cfg = any((folder / c).is_file() for c in configs)
        return str(folder) if has_cfg and _has_weights(folder) else None
    try:
        from huggingface_hub import snapshot_download

        snap = snapshot_download(model, local_files_only=True)
    except Exception:  # not cached (LocalEntryNotFoundError), or a bad id
        return None
    snap = Path(snap)
    if any((snap / c).is_file() for c in configs) and _has_weights(snap):
        return f"Hugging Face cache ({snap})"
    return None


def _has_weights(folder: Path) -> bool:
    """Safetensors weights in ``folder`` or its subfolders (a diffusers pipeline keeps one
    folder per model)."""
    return any(folder.rglob("*.safetensors")) or any(folder.rglob("*.safetensors.index.json"))


def torch_device(device: str, key: str) -> Check:
    import torch

    if device == "auto":
        if torch.cuda.is_available():
            return Check("device", f"cuda ({torch.cuda.get_device_name(0)})")
        return Check("device", "cpu (no GPU: minutes per tile)")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ModelUnavailableError(f"{key} is {device!r} but torch sees no GPU on this machine "
                                    "(use 'auto' or 'cpu', or run on the GPU pool)")
    return Check("device", device)
