"""Where a model runs: the ``device`` and ``dtype`` settings of the SAM 3 segmenter and the
GenPC completer resolved against the torch of this machine, in one place."""

from __future__ import annotations

from .errors import ModelUnavailableError


def resolve(torch, device: str, dtype: str, *, key: str, gpu_dtype: str, without_gpu: str | None = None):
    """(torch.device, torch.dtype) of a model's settings ``device`` and ``dtype`` (``key``
    names the device setting in errors).

    ``device`` 'auto' is cuda when torch sees a GPU, else the CPU — or, with
    ``without_gpu`` (what to tell the user), refused: a model that takes hours on a CPU.
    A cuda device on a machine without a GPU is refused in one line. ``dtype`` 'auto' is
    ``gpu_dtype`` on a GPU and float32 on the CPU."""
    gpu = torch.cuda.is_available()
    if device == "auto":
        if not gpu and without_gpu:
            raise ModelUnavailableError(without_gpu)
        device = "cuda" if gpu else "cpu"
    if device.startswith("cuda") and not gpu:
        raise ModelUnavailableError(f"{key} is {device!r} but torch sees no GPU on this machine")
    name = dtype if dtype != "auto" else (gpu_dtype if device.startswith("cuda") else "float32")
    return torch.device(device), getattr(torch, name)
