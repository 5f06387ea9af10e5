"""The device and dtype settings of the SAM 3 segmenter and the GenPC completer, resolved in
one place (zvec_core.devices): 'auto' by what torch sees, a GPU asked for where there is
none refused in one line."""

from __future__ import annotations

import pytest
import torch

from zvec_core.devices import resolve
from zvec_core.errors import ModelUnavailableError


@pytest.mark.parametrize("gpu", [False, True])
def test_auto_follows_what_torch_sees(monkeypatch, gpu):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: gpu)
    device, dtype = resolve(torch, "auto", "auto", key="k", gpu_dtype="bfloat16")
    assert (device.type, dtype) == (("cuda", torch.bfloat16) if gpu else ("cpu", torch.float32))
    assert resolve(torch, "auto", "float16", key="k", gpu_dtype="bfloat16")[1] == torch.float16
    assert resolve(torch, "cpu", "auto", key="k", gpu_dtype="float16") == (torch.device("cpu"), torch.float32)


def test_a_gpu_asked_for_where_there_is_none_is_refused_in_one_line(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ModelUnavailableError, match=r"^segment.sam3.device is 'cuda:1' but torch sees no GPU"):
        resolve(torch, "cuda:1", "auto", key="segment.sam3.device", gpu_dtype="bfloat16")
    with pytest.raises(ModelUnavailableError, match="^hours on a CPU$"):  # 'auto' where a CPU will not do
        resolve(torch, "auto", "auto", key="k", gpu_dtype="float16", without_gpu="hours on a CPU")


def test_both_models_resolve_through_it(monkeypatch):
    from zvec_core.complete.genpc._runtime import device_and_dtype
    from zvec_core.config import GenPCConfig, Sam3SegmenterConfig
    from zvec_core.segment._sam3 import Sam3Segmenter

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert device_and_dtype(GenPCConfig()) == (torch.device("cuda"), torch.float16)
    assert Sam3Segmenter(Sam3SegmenterConfig()).device_and_dtype() == (torch.device("cuda"), torch.bfloat16)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ModelUnavailableError, match="needs a GPU"):
        device_and_dtype(GenPCConfig())
    assert Sam3Segmenter(Sam3SegmenterConfig()).device_and_dtype() == (torch.device("cpu"), torch.float32)
    with pytest.raises(ModelUnavailableError, match="segment.sam3.device is 'cuda'"):
        Sam3Segmenter(Sam3SegmenterConfig(device="cuda")).device_and_dtype()
