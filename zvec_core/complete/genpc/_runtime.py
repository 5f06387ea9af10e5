"""Where and how GenPC's models run: device, dtype, offloading, loading errors."""

from __future__ import annotations

from ...config import GenPCConfig
from ...devices import resolve
from ...errors import ModelUnavailableError, first_line

HOW_TO_GET = ("run `zvec models fetch genpc` on a machine with internet (or copy the folders "
              "here) and set the complete.genpc model settings to them, or keep the Hub ids with "
              "the Hugging Face cache in place")


def torch_or_fail():
    try:
        import diffusers  # noqa: F401
        import torch
        import transformers  # noqa: F401
    except ImportError as exc:
        raise ModelUnavailableError(f"the genpc completer needs diffusers and transformers ({exc}); "
                                    "install the extra: pip install 'zvec[genpc]'") from None
    return torch


def device_and_dtype(config: GenPCConfig):
    """(torch.device, torch.dtype) of ``config``; 'auto' refuses a machine without a GPU
    (the real models take hours per vehicle on a CPU) and takes float16 on a GPU."""
    return resolve(torch_or_fail(), config.device, config.dtype, key="complete.genpc.device", gpu_dtype="float16",
                   without_gpu="the genpc completer needs a GPU and torch sees none on this machine: run it on "
                               "the GPU pool (README: deployments), or set complete.genpc.device = 'cpu'")


def load_failed(what: str, model: str, exc: BaseException) -> ModelUnavailableError:
    first = first_line(exc)
    return ModelUnavailableError(f"cannot load the GenPC {what} from {model!r} ({first[:160]}): {HOW_TO_GET}")


def place(pipe, config: GenPCConfig, device, dtype):
    """Move a diffusers pipeline to ``device``/``dtype`` or set up its CPU offloading."""
    pipe.set_progress_bar_config(disable=True)
    if pipe.dtype != dtype:  # (a cast to the dtype it has only makes diffusers warn)
        pipe.to(dtype=dtype)
    if config.offload == "none" or device.type == "cpu":
        return pipe.to(device)
    if config.offload == "model":
        pipe.enable_model_cpu_offload(device=device)
    else:
        pipe.enable_sequential_cpu_offload(device=device)
    return pipe


def generator(seed: int):
    """A CPU generator: the same seed gives the same noise on any device (diffusers'
    ``randn_tensor`` draws on the generator's device and moves the tensor)."""
    return torch_or_fail().Generator("cpu").manual_seed(seed)
