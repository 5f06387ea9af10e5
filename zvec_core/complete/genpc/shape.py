"""GenPC stage 3, image → 3D: Shap-E image-to-3D (diffusers ``ShapEImg2ImgPipeline``,
``openai/shap-e-img2img``), its implicit surface meshed and sampled with colours.

Why Shap-E: the issue asks for a model whose code installs from a package registry.
diffusers (already in the stack, pinned once) carries Shap-E whole — image encoder, prior,
and the renderer whose MLP holds the signed distance and colour fields. ``hy3dgen``
(Hunyuan3D-2's shape model) is on the registry as well and makes finer shapes, but it
brings its own stack (a custom rasteriser, mesh tools, background removal) around a
~1 B-parameter DiT; GenPC's own InstantMesh and TRELLIS are not packaged (NOTES.md). The
stage's interface is ``generate(image) → (points, colours)``, so another model slots in.

The mesh comes from the renderer's fields directly: the latent is projected into the
renderer's MLP (as diffusers ``ShapERenderer.decode_to_mesh`` does), the signed distance
is queried on a ``grid``³ lattice of Shap-E's [-1, 1]³ volume with a negative border (a
closed surface), meshed by scikit-image's marching cubes, and the MLP's colour head read
at the vertices. (diffusers meshes with a lookup table stored in the checkpoint's
buffers; scikit-image needs none, so a tiny model built from a config meshes too.)
"""

from __future__ import annotations

import numpy as np

from ...config import GenPCConfig
from ...errors import ZvecError
from . import _runtime


class GenerationError(ZvecError):
    """A generative model gave nothing usable for this vehicle (its run fails, the scan
    goes on)."""


class ImageTo3D:
    """``pipe``: a ready ``ShapEImg2ImgPipeline`` (tests build tiny random ones); otherwise
    it loads lazily from ``config.shape``."""

    def __init__(self, config: GenPCConfig, pipe=None):
        self.config = config
        self._pipe = pipe
        self._placed = False

    def load(self):
        _runtime.torch_or_fail()
        from diffusers import ShapEImg2ImgPipeline

        device, dtype = _runtime.device_and_dtype(self.config)
        if self._pipe is None:
            cfg = self.config.shape
            try:
                self._pipe = ShapEImg2ImgPipeline.from_pretrained(
                    cfg.model, torch_dtype=dtype, local_files_only=not self.config.download, revision=cfg.revision)
            except (OSError, ValueError) as exc:
                raise _runtime.load_failed("image-to-3D model (Shap-E)", cfg.model, exc) from None
        if not self._placed:
            self._pipe = _runtime.place(self._pipe, self.config, device, dtype)
            self._placed = True
        return self._pipe

    def generate(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P, 3) points on the generated object's surface in Shap-E's frame and their (P, 3)
        colours in [0, 1], for an (H, W, 3) uint8 image of the object on white."""
        from PIL import Image

        torch = _runtime.torch_or_fail()
        pipe = self.load()
        cfg = self.config.shape
        device, dtype = _runtime.device_and_dtype(self.config)
        latents = pipe(Image.fromarray(np.asarray(image, np.uint8)), num_inference_steps=cfg.steps,
                       guidance_scale=cfg.guidance, generator=_runtime.generator(self.config.seed),
                       output_type="latent").images
        # the renderer is queried directly (decode_mesh) and diffusers leaves it out of CPU
        # offloading: on the device whatever ``offload`` says
        renderer = pipe.shap_e_renderer.to(device=device, dtype=dtype)
        with torch.no_grad():
            verts, faces, colours = decode_mesh(renderer, latents[0][None].to(device=device, dtype=dtype),
                                                cfg.grid)
        if len(faces) == 0:
            raise GenerationError("the image-to-3D model gave no surface for this vehicle (its signed "
                                  "distance field has no zero crossing)")
        rng = np.random.default_rng(self.config.seed)
        return sample_mesh(verts, faces, colours, cfg.points, rng)


def decode_mesh(renderer, latent, grid: int, batch: int = 65536):
    """(V, 3) vertices, (F, 3) faces and (V, 3) colours in [0, 1] of the surface a Shap-E
    latent ``(1, tokens, d)`` encodes, meshed on a ``grid``³ lattice."""
    import torch
    from skimage.measure import marching_cubes

    params = renderer.params_proj(latent)
    for name, param in renderer.mlp.state_dict().items():
        if f"nerstf.{name}" in params:
            param.copy_(params[f"nerstf.{name}"].squeeze(0))
    lo = renderer.volume.bbox_min.detach().float().cpu().numpy().reshape(3)
    hi = renderer.volume.bbox_max.detach().float().cpu().numpy().reshape(3)
    axes = [np.linspace(lo[i], hi[i], grid) for i in range(3)]
    lattice = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    dtype = next(renderer.mlp.parameters()).dtype
    device = next(renderer.mlp.parameters()).device

    def query(points: np.ndarray, what: str) -> np.ndarray:
        out = []
        for s in range(0, len(points), batch):
            pos = torch.as_tensor(points[s : s + batch], dtype=dtype, device=device)[None]
            res = renderer.mlp(position=pos, direction=None, ts=None, nerf_level="fine", rendering_mode="stf")
            out.append(getattr(res, what)[0].float().cpu().numpy())
        return np.concatenate(out) if out else np.zeros((0, 3))

    field = query(lattice, "signed_distance").reshape(grid, grid, grid)
    padded = np.full((grid + 2,) * 3, -1.0, np.float32)  # outside all round: a closed surface
    padded[1:-1, 1:-1, 1:-1] = field
    if not (padded.max() > 0):
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3))
    step = (hi - lo) / (grid - 1)
    verts, faces, _, _ = marching_cubes(padded, level=0.0, spacing=tuple(step))
    verts = verts - step + lo  # the padding's extra layer
    colours = np.clip(query(verts, "channels"), 0.0, 1.0)
    return verts, faces.astype(np.int64), colours


def sample_mesh(verts: np.ndarray, faces: np.ndarray, colours: np.ndarray, n: int,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform by area on a triangle mesh, with colours interpolated from its
    vertices (barycentric)."""
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not area.sum() > 0:
        raise GenerationError("the image-to-3D model gave a surface of zero area for this vehicle")
    pick = rng.choice(len(faces), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.column_stack([1 - s, s * (1 - r2), s * r2])
    points = np.einsum("nk,nkd->nd", w, tri[pick])
    col = np.einsum("nk,nkd->nd", w, colours[faces[pick]])
    return points, col
