"""The GenPC completer (Li, Zhu, Wei, CVPR 2025; public code liannuaa/GenPC, MIT): a
vehicle completed by generative models, for GPU workers.

One module per stage, each usable alone:

1. :mod:`.view` — depth prompting: best view on a Fibonacci sphere (hidden-point
   removal), depth map, holes inpainted (cv2);
2. :mod:`.image` — depth → image: SDXL + a depth ControlNet (diffusers), object cut out;
3. :mod:`.shape` — image → 3D: Shap-E (diffusers), meshed and sampled with colours;
4. :mod:`.fusion` — pose/scale search (Chamfer xyz + colour, ICP, per-axis scales), merge
   that keeps every observed point.

GenPC's optional SDS refinement of 3D Gaussians (the paper's; not in its released code) is
not built. Models load once per process (``get_completer`` keeps one completer per
configuration) and run one vehicle at a time per process (a lock: one GPU, one job).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from ...config import GenPCConfig
from .. import RULE_GENERATIVE, Completion
from . import _runtime
from .fusion import fuse
from .image import DepthToImage, colours_at, cut_out, foreground
from .shape import GenerationError, ImageTo3D
from .view import depth_prompt

# fewer measured points than this give no view to prompt from: kept as measured
MIN_POINTS = 50


class GenPCCompleter:
    """``complete(partial, ground)`` through the four stages. ``image_pipe``/``shape_pipe``:
    ready diffusers pipelines (tests build tiny random ones from configs); otherwise they
    load from ``config`` on the first vehicle."""

    name = "genpc"

    def __init__(self, config: GenPCConfig | None = None, *, image_pipe=None, shape_pipe=None):
        self.config = config or GenPCConfig()
        self.depth_to_image = DepthToImage(self.config, image_pipe)
        self.image_to_3d = ImageTo3D(self.config, shape_pipe)
        self._lock = threading.Lock()

    def complete(self, partial: np.ndarray, ground: float | None = None) -> Completion:
        partial = np.asarray(partial, dtype=np.float64)
        if len(partial) < MIN_POINTS:
            return Completion(partial.copy(), np.zeros(len(partial), bool),
                              {"note": f"fewer than {MIN_POINTS} measured points: kept as measured"})
        with self._lock:
            return self._complete(partial, ground)

    def _complete(self, partial: np.ndarray, ground: float | None) -> Completion:
        torch = _runtime.torch_or_fail()
        cfg = self.config
        device, dtype = _runtime.device_and_dtype(cfg)
        on_gpu = device.type == "cuda"
        if on_gpu:
            torch.cuda.reset_peak_memory_stats(device)
        seconds: dict[str, float] = {}
        t = time.perf_counter()

        def lap(name: str):
            nonlocal t
            now = time.perf_counter()
            seconds[name] = round(now - t, 3)
            t = now

        prompt = depth_prompt(partial, cfg.view)
        lap("depth_prompt")
        image = self.depth_to_image.generate(prompt.inpainted)
        mask = foreground(image, prompt.silhouette, cfg.image.foreground_tolerance)
        if not mask.any():
            raise GenerationError("the generated image holds no object where the depth map is")
        lap("depth_to_image")
        points, colours = self.image_to_3d.generate(cut_out(image, mask))
        lap("image_to_3d")
        rgb = colours_at(image, np.where(prompt.seen[:, None], prompt.pixels, np.nan), cfg.view.resolution, mask)
        fused = fuse(partial, points, cfg.fusion, partial_rgb=rgb, generated_rgb=colours,
                     up_axis=cfg.shape.up_axis, ground=ground, seed=cfg.seed)
        lap("fusion")
        n, m = len(partial), len(fused.points)
        info = {"backend": "genpc", "stage_seconds": seconds, "device": str(device), "dtype": str(dtype).split(".")[-1],
                "view": [round(float(v), 4) for v in prompt.camera.eye], "seen": int(prompt.seen.sum()),
                "holes_px": int(prompt.holes.sum()), "fusion": fused.info,
                "gpu_peak_mb": round(torch.cuda.max_memory_allocated(device) / 2**20, 1) if on_gpu else None}
        return Completion(np.concatenate([partial, fused.points]), np.r_[np.zeros(n, bool), np.ones(m, bool)], info,
                          rule=np.r_[np.zeros(n, np.uint8), np.full(m, RULE_GENERATIVE, np.uint8)],
                          confidence=np.r_[np.ones(n, np.float32), fused.confidence])


__all__ = ["GenPCCompleter", "GenerationError"]
