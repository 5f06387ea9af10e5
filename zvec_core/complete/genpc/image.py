"""GenPC stage 2, depth → image: SDXL with a depth ControlNet, then the object cut out.

GenPC's ``controlnet`` option (tools/controlnet_depth.py): ``stabilityai/stable-diffusion
-xl-base-1.0`` + ``xinsir/controlnet-depth-sdxl-1.0`` + ``madebyollin/sdxl-vae-fp16-fix``,
an Euler-ancestral scheduler, 30 steps, the class in the prompt. GenPC cuts the object
out with RMBG or SAM; here the cut is the depth map's own silhouette (the ControlNet
draws the object where the depth is) trimmed to the pixels whose colour differs from the
border's, so that no second model is needed.
"""

from __future__ import annotations

import numpy as np

from ...config import GenPCConfig
from . import _runtime


class DepthToImage:
    """Depth-conditioned image synthesis. ``pipe``: a ready
    ``StableDiffusionXLControlNetPipeline`` (tests build tiny random ones from configs);
    otherwise it loads lazily from ``config.image`` on first use."""

    def __init__(self, config: GenPCConfig, pipe=None):
        self.config = config
        self._pipe = pipe
        self._placed = False

    def load(self):
        _runtime.torch_or_fail()
        from diffusers import (AutoencoderKL, ControlNetModel, EulerAncestralDiscreteScheduler,
                               StableDiffusionXLControlNetPipeline)

        device, dtype = _runtime.device_and_dtype(self.config)
        if self._pipe is None:
            cfg = self.config.image
            kw = dict(torch_dtype=dtype, local_files_only=not self.config.download, revision=cfg.revision)
            try:
                controlnet = ControlNetModel.from_pretrained(cfg.controlnet, **kw)
            except (OSError, ValueError) as exc:
                raise _runtime.load_failed("depth ControlNet", cfg.controlnet, exc) from None
            extra = {}
            if cfg.vae:
                try:
                    extra["vae"] = AutoencoderKL.from_pretrained(cfg.vae, **kw)
                except (OSError, ValueError) as exc:
                    raise _runtime.load_failed("VAE", cfg.vae, exc) from None
            try:
                pipe = StableDiffusionXLControlNetPipeline.from_pretrained(cfg.model, controlnet=controlnet,
                                                                           **extra, **kw)
            except (OSError, ValueError) as exc:
                raise _runtime.load_failed("SDXL pipeline", cfg.model, exc) from None
            pipe.scheduler = EulerAncestralDiscreteScheduler.from_config(pipe.scheduler.config)
            self._pipe = pipe
        if not self._placed:
            self._pipe = _runtime.place(self._pipe, self.config, device, dtype)
            self._placed = True
        return self._pipe

    def generate(self, depth: np.ndarray) -> np.ndarray:
        """(R, R, 3) uint8 image of the object for an (H, W) uint8 depth map (near =
        bright), ``R = config.image.resolution``; the same seed gives the same image."""
        from PIL import Image

        pipe = self.load()
        cfg = self.config.image
        res = cfg.resolution // 8 * 8
        control = Image.fromarray(np.asarray(depth, np.uint8)).convert("RGB").resize((res, res), Image.BICUBIC)
        out = pipe(cfg.prompt, negative_prompt=cfg.negative_prompt, image=control,
                   controlnet_conditioning_scale=cfg.conditioning_scale, width=res, height=res,
                   num_inference_steps=cfg.steps, guidance_scale=cfg.guidance,
                   generator=_runtime.generator(self.config.seed), output_type="np")
        image = np.asarray(out.images[0], np.float32)
        return np.clip(np.round(image * 255), 0, 255).astype(np.uint8)


def foreground(image: np.ndarray, silhouette: np.ndarray, tolerance: float) -> np.ndarray:
    """(R, R) bool: the object's pixels in a generated image.

    The depth map's silhouette, scaled to the image and dilated by 2 % of its edge, less
    the pixels within ``tolerance`` (RGB, 0–1, Euclidean) of the median colour of the
    image's border; the silhouette shrunk by the same margin is always kept (an object
    painted in the background's colour is still the object)."""
    import cv2

    image = np.asarray(image)
    res = image.shape[0]
    sil = cv2.resize(silhouette.astype(np.uint8), (image.shape[1], res), interpolation=cv2.INTER_NEAREST)
    k = max(3, int(round(0.02 * res)) * 2 + 1)
    kernel = np.ones((k, k), np.uint8)
    grown = cv2.dilate(sil, kernel).astype(bool)
    core = cv2.erode(sil, kernel).astype(bool)
    border = np.concatenate([image[0], image[-1], image[:, 0], image[:, -1]]).astype(np.float32) / 255
    background = np.median(border, axis=0)
    differs = np.linalg.norm(image.astype(np.float32) / 255 - background, axis=-1) > tolerance
    return core | (grown & differs)


def cut_out(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The image with everything outside ``mask`` white (image-to-3D models take an object
    on a clean background)."""
    out = np.array(image, copy=True)
    out[~mask] = 255
    return out


def colours_at(image: np.ndarray, pixels: np.ndarray, map_resolution: int, mask: np.ndarray) -> np.ndarray:
    """(N, 3) float colours in [0, 1] the image has at depth-map ``pixels`` (row, col) of
    points; NaN for points outside the image or off the object's ``mask``."""
    scale = image.shape[0] / map_resolution
    pixels = np.asarray(pixels, dtype=np.float64)
    rc = np.floor(np.nan_to_num(pixels, nan=-1.0) * scale).astype(np.int64)
    ok = np.isfinite(pixels).all(axis=1) & (rc >= 0).all(axis=1) & (rc[:, 0] < image.shape[0]) & (rc[:, 1] < image.shape[1])
    out = np.full((len(pixels), 3), np.nan)
    r, c = rc[ok, 0], rc[ok, 1]
    on = mask[r, c]
    idx = np.flatnonzero(ok)[on]
    out[idx] = image[r[on], c[on]].astype(np.float64) / 255
    return out
