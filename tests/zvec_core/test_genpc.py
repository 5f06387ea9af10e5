"""The GenPC completer (issue 18): each stage on synthetic vehicles, then the whole backend
end to end with tiny randomly initialised diffusers models built from configs (real
pipelines, real tensors, no download), loaded through its own loading code."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from zvec_core.complete import RULE_GENERATIVE, get_completer
from zvec_core.complete.genpc import GenPCCompleter, GenerationError
from zvec_core.complete.genpc import fusion as F
from zvec_core.complete.genpc.image import DepthToImage, colours_at, cut_out, foreground
from zvec_core.complete.genpc.shape import decode_mesh, sample_mesh
from zvec_core.complete.genpc.view import (Camera, best_view, depth_prompt, fibonacci_sphere, splat,
                                           visible)
from zvec_core.config import GenPCConfig, GenPCFusionConfig, GenPCViewConfig
from zvec_core.errors import ModelUnavailableError
from zvec_core.metrics import chamfer_l1_genpc
from zvec_core.normalize import normalize
from zvec_core.synth import make_partial_vehicle

from . import tiny_genpc

TINY = tiny_genpc.TINY


def _vehicle(seed: int, view: str):
    pv = make_partial_vehicle(seed, view=view, points=5000)
    canonical, t = normalize(pv.points)
    return canonical, t.forward(pv.surface), float(t.forward(pv.center[None])[0, 1])


# -------------------------------------------------------------------- depth prompting

def test_fibonacci_sphere_is_even():
    eyes = fibonacci_sphere(500, 2.0)
    np.testing.assert_allclose(np.linalg.norm(eyes, axis=1), 2.0)
    assert np.abs(eyes.mean(axis=0)).max() < 0.02
    d, _ = cKDTree(eyes).query(eyes, k=2)
    assert d[:, 1].std() / d[:, 1].mean() < 0.15  # every eye about as far from its nearest


def test_camera_projects_right_up_and_depth():
    cam = Camera.looking_at_origin(np.array([0.0, 0.0, 2.0]), 60.0)  # on +z looking towards −z
    uv, depth = cam.project(np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 3.0]]))
    np.testing.assert_allclose(uv[0], 0.0, atol=1e-12)
    assert depth[0] == pytest.approx(2.0)
    # from +z looking at the origin with y up, world +x is on the right (right-handed)
    assert uv[1, 0] > 0 and abs(uv[1, 1]) < 1e-12
    assert uv[2, 1] > 0 and uv[2, 1] == pytest.approx(0.25 / np.tan(np.radians(30)))
    assert np.isnan(uv[3]).all()  # behind the camera
    np.testing.assert_allclose(cam.rotation @ cam.rotation.T, np.eye(3), atol=1e-12)


def test_hidden_point_removal_sees_the_near_side_of_a_sphere(rng):
    p = rng.normal(size=(2000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    seen = visible(p, np.array([[0.0, 0.0, 5.0]]), 100.0)[0]
    assert seen[p[:, 2] > 0.5].mean() > 0.95 and seen[p[:, 2] < -0.2].mean() < 0.02


def test_best_view_faces_both_seen_faces_from_above(rng):
    # an L of a flank (z = −0.2, facing −z) and an end face (x = 0.5, facing +x)
    flank = np.c_[rng.uniform(-0.5, 0.5, 1500), rng.uniform(0, 0.3, 1500), np.full(1500, -0.2)]
    end = np.c_[np.full(600, 0.5), rng.uniform(0, 0.3, 600), rng.uniform(-0.2, 0.2, 600)]
    cfg = GenPCViewConfig(views=200, hpr_points=1000)
    cam, seen = best_view(np.concatenate([flank, end]), cfg)
    assert cam.eye[2] < 0 and cam.eye[0] > 0 and cam.eye[1] >= 0
    assert seen.mean() > 0.8
    high = GenPCViewConfig(views=200, hpr_points=1000, min_elevation=40)
    cam, _ = best_view(np.concatenate([flank, end]), high)
    assert np.degrees(np.arcsin(cam.eye[1] / np.linalg.norm(cam.eye))) >= 40 - 1e-6


def test_splat_keeps_the_nearest_point_of_a_pixel():
    img = splat(np.array([[2.2, 3.7], [2.9, 3.1], [5.0, 5.0]]), np.array([0.3, 0.8, 0.5]), 8, 1,
                nearest=np.array([1.0, 0.5, 2.0]))
    assert img[2, 3] == pytest.approx(0.8) and img[5, 5] == pytest.approx(0.5)
    assert np.count_nonzero(img) == 2
    assert np.count_nonzero(splat(np.array([[4.0, 4.0]]), np.array([1.0]), 8, 2)) == 9


def test_depth_map_of_a_tilted_plane_with_a_hole(rng):
    # a plane facing the camera, tilted so that its +x edge is nearer; a square hole in it
    x, y = np.meshgrid(np.linspace(-0.5, 0.5, 120), np.linspace(-0.5, 0.5, 120))
    x, y = x.ravel(), y.ravel()
    keep = ~((np.abs(x) < 0.08) & (np.abs(y) < 0.08))
    pts = np.c_[x, y, 0.3 * x][keep]
    cam = Camera.looking_at_origin(np.array([0.0, 0.0, 1.6]), 49.1)
    cfg = GenPCViewConfig(resolution=64, point_size=1, mask_pixel_rate=6)
    dp = depth_prompt(pts, cfg, camera=cam, seen=np.ones(len(pts), bool))
    rows = dp.depth[20:44]
    painted = rows > 0
    # near = bright: +x, the near edge, is on the image's right, so brightness grows with the column
    counts = painted.sum(axis=0)
    cols = np.where(counts > 0, np.where(painted, rows, 0).sum(axis=0) / np.maximum(counts, 1), np.nan)
    good = np.isfinite(cols)
    assert good.sum() > 40 and np.all(np.diff(cols[good]) > -1e-3) and cols[good][-1] > cols[good][0] + 0.5
    assert dp.depth.max() <= 0.9 + 1e-6 and dp.depth[dp.depth > 0].min() >= 0.1 - 1e-6
    # the hole is found (the removed points' pixels, well inside it) and filled with values
    # of the plane around it
    from zvec_core.complete.genpc.view import frame, to_pixels

    inner = ~keep & (np.abs(x) < 0.05) & (np.abs(y) < 0.05)
    uv_all, _ = cam.project(np.c_[x, y, 0.3 * x])
    centre, scale = frame(uv_all[keep], cfg.padding)
    px = np.floor(to_pixels(uv_all[inner], centre, scale, 64)).astype(int)
    assert dp.holes[px[:, 0], px[:, 1]].mean() > 0.95
    # holes are pixels no point painted within the reach of one (GenPC's mask: a ring round
    # the outline too); none farther
    from scipy.ndimage import distance_transform_cdt

    reach = distance_transform_cdt(dp.depth == 0, metric="chessboard")
    assert (dp.depth[dp.holes] == 0).all() and reach[dp.holes].max() <= cfg.point_size * cfg.mask_pixel_rate
    r0, c0 = px.min(axis=0) - 4
    r1, c1 = px.max(axis=0) + 5
    filled = dp.inpainted[px[:, 0], px[:, 1]].astype(float)
    box = dp.inpainted[r0:r1, c0:c1][dp.depth[r0:r1, c0:c1] > 0].astype(float)
    assert box.min() - 3 <= filled.min() and filled.max() <= box.max() + 3
    # every point projects into the frame, inside the padding
    assert (dp.pixels >= 0.15 * 64 - 1).all() and (dp.pixels <= 0.85 * 64 + 1).all()


# -------------------------------------------------------------------- image stage

def test_foreground_and_colours():
    img = np.full((40, 40, 3), 250, np.uint8)
    img[10:30, 10:30] = [200, 30, 30]
    img[18:22, 18:22] = [250, 250, 250]  # a white patch on the object: kept (the silhouette's core)
    sil = np.zeros((20, 20), bool)
    sil[5:15, 5:15] = True
    mask = foreground(img, sil, 0.12)
    assert mask[10:30, 10:30].mean() > 0.97 and not mask[:8].any() and not mask[:, 33:].any()
    assert mask[18:22, 18:22].all()
    white = cut_out(img, mask)
    assert (white[~mask] == 255).all() and (white[mask] == img[mask]).all()
    rgb = colours_at(img, np.array([[6.0, 6.0], [1.0, 1.0], [np.nan, 3.0], [25.0, 2.0]]), 20, mask)
    np.testing.assert_allclose(rgb[0], np.array([200, 30, 30]) / 255)
    assert np.isnan(rgb[1:]).all()  # off the object, not projected, off the image


@pytest.fixture(scope="module")
def tiny_pipes():
    return tiny_genpc.sdxl_controlnet(), tiny_genpc.shap_e()


def test_depth_to_image_runs_the_real_pipeline_and_is_seeded(tiny_pipes):
    cfg = GenPCConfig.model_validate(TINY)
    stage = DepthToImage(cfg, tiny_pipes[0])
    depth = np.zeros((64, 64), np.uint8)
    depth[16:48, 8:56] = np.linspace(230, 40, 48).astype(np.uint8)
    a, b = stage.generate(depth), stage.generate(depth)
    assert a.shape == (64, 64, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    other = DepthToImage(GenPCConfig.model_validate({**TINY, "seed": 1}), tiny_pipes[0]).generate(depth)
    assert np.abs(other.astype(int) - a).mean() > 1


# -------------------------------------------------------------------- image-to-3D stage

def test_shape_decoder_meshes_the_renderer_field(tiny_pipes):
    import torch

    renderer = tiny_pipes[1].shap_e_renderer
    latent = torch.randn(1, 32, 32, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        verts, faces, colours = decode_mesh(renderer, latent, 20)
    assert len(faces) > 50 and faces.max() < len(verts)
    assert (np.abs(verts) <= 1.0 + 2 / 19 + 1e-6).all()  # Shap-E's volume and the closing border
    assert colours.shape == verts.shape and (colours >= 0).all() and (colours <= 1).all()


class _SphereField(torch_module := __import__("torch").nn.Module):
    """A stand-in for the renderer's MLP with a known field: a ball of radius 0.4 centred at
    (0.2, 0, 0) (positive inside, as Shap-E's), coloured by position."""

    def forward(self, *, position, direction, ts, nerf_level, rendering_mode):
        from types import SimpleNamespace

        centre = position.new_tensor([0.2, 0.0, 0.0])
        sdf = 0.4 - (position - centre).norm(dim=-1, keepdim=True)
        return SimpleNamespace(signed_distance=sdf, channels=(position + 1) / 2)


def test_shape_decoder_puts_the_surface_where_the_field_is_zero():
    import torch
    from types import SimpleNamespace

    mlp = _SphereField()
    mlp.register_parameter("w", torch.nn.Parameter(torch.zeros(1)))  # gives the decoder a dtype and device
    renderer = SimpleNamespace(params_proj=lambda latent: {}, mlp=mlp,
                               volume=SimpleNamespace(bbox_min=torch.tensor([-1.0, -1, -1]),
                                                      bbox_max=torch.tensor([1.0, 1, 1])))
    with torch.no_grad():
        verts, faces, colours = decode_mesh(renderer, torch.zeros(1, 1, 1), 41)
    r = np.linalg.norm(verts - [0.2, 0, 0], axis=1)
    assert np.abs(r - 0.4).max() < 0.01  # marching cubes on a 5 cm lattice: within a few mm
    np.testing.assert_allclose(colours, (verts + 1) / 2, atol=1e-6)
    area = 0.5 * np.linalg.norm(np.cross(verts[faces[:, 1]] - verts[faces[:, 0]],
                                         verts[faces[:, 2]] - verts[faces[:, 0]]), axis=1).sum()
    assert area == pytest.approx(4 * np.pi * 0.4 ** 2, rel=0.03)


def test_sample_mesh_is_uniform_by_area_with_interpolated_colours(rng):
    # two triangles of areas 1 and 3 in the z = 0 plane; colour = position (linear)
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [3, 0, 0], [3, 2, 0], [6, 0, 0]], float)
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    pts, col = sample_mesh(verts, faces, verts / 6, 20000, rng)
    left = pts[:, 0] < 1.5
    assert left.mean() == pytest.approx(0.25, abs=0.015)
    np.testing.assert_allclose(col, pts / 6, atol=1e-12)
    assert np.allclose(pts[:, 2], 0)
    with pytest.raises(GenerationError):
        sample_mesh(verts[:3] * 0, faces[:1], verts[:3], 10, rng)


# -------------------------------------------------------------------- fusion

def test_up_axis_and_laying_along_x(rng):
    for axis in "xyz":
        m = F._UP[axis]
        assert np.linalg.det(m) == pytest.approx(1.0)
        e = np.eye(3)["xyz".index(axis)]
        np.testing.assert_allclose(F.to_y_up(e[None], axis)[0], [0, 1, 0], atol=1e-12)
    box = rng.uniform([-0.2, 0, -1.5], [0.2, 0.5, 1.5], (3000, 3)) + [5, 0, 1]  # long along z
    laid = F.lay_along_x(box)
    span = laid.max(axis=0) - laid.min(axis=0)
    assert span[0] == pytest.approx(1.0) and span[2] < 0.2
    np.testing.assert_allclose((laid.max(axis=0) + laid.min(axis=0)) / 2, 0, atol=1e-9)


def _as_generated(truth: np.ndarray, rng) -> np.ndarray:
    """The true surface as an image-to-3D model might hand it: z-up, turned 90°, shrunk,
    moved, resampled."""
    g = truth[rng.choice(len(truth), 12000)] @ F._yaw(90).T
    return np.c_[g[:, 0], -g[:, 2], g[:, 1]] * 0.37 + [3.0, -1.0, 2.0]


@pytest.mark.parametrize("seed,view", [(5, "side"), (4, "front")])
def test_fusion_fed_the_true_car_recovers_it(seed, view, rng):
    """Fusion alone, given the complete car in another frame and scale, places it: the
    fused cloud is nearer the truth than the prior backend's completion."""
    partial, truth, ground = _vehicle(seed, view)
    fused = F.fuse(partial, _as_generated(truth, rng), GenPCFusionConfig(scales=(0.8, 1.5, 11)),
                   up_axis="z", ground=ground)
    done = np.concatenate([partial, fused.points])
    prior = get_completer().complete(partial, ground=ground).points
    assert chamfer_l1_genpc(done, truth) <= chamfer_l1_genpc(prior, truth)
    assert chamfer_l1_genpc(done, truth) < 0.5 * chamfer_l1_genpc(partial, truth)
    # only what the partial lacks is added, nothing under the ground
    d, _ = cKDTree(partial).query(fused.points)
    assert d.min() > 0.01 and fused.points[:, 1].min() >= ground
    assert fused.info["fit"] < 0.01
    # confidence falls with the distance from the evidence
    from scipy.stats import spearmanr

    assert spearmanr(fused.confidence, d).statistic < -0.9


def _red_side(colour_weight: float, rng) -> list[float]:
    """Where the red half of a symmetric box lands (mean x) when aligned to a partial whose
    red is at +x, from the box as given and turned 180° (geometry alone cannot tell)."""
    def shell(n):
        box = rng.uniform([-0.5, 0, -0.2], [0.5, 0.4, 0.2], (n, 3))
        box = box[(np.abs(box[:, 2]) > 0.18) | (np.abs(box[:, 0]) > 0.48)]
        return box, np.where((box[:, 0] > 0)[:, None], [1.0, 0, 0], [0, 0, 1.0])

    partial, p_rgb = shell(6000)
    seen = partial[:, 2] < -0.15
    box, rgb = shell(8000)  # sampled apart from the partial, as a generated cloud is
    red = rgb[:, 0] == 1.0
    cfg = GenPCFusionConfig(scales=(1.0, 1.0, 1), axis_scales=(1.0, 1.0, 1), yaw_starts=2,
                            colour_weight=colour_weight)
    out = []
    for turn in (0.0, 180.0):
        gen = box @ F._yaw(turn).T
        m, _ = F.align(partial[seen], gen, cfg, partial_rgb=p_rgb[seen], generated_rgb=rgb)
        out.append(float(F._apply(m, gen)[red, 0].mean()))
    return out


def test_fusion_uses_the_colour_term():
    """Paper Eq. 3's β: of two placements equal in geometry, the one whose colours match
    the partial's wins (four draws of the box); without it, the sampling noise decides
    (three of the four draws turn the box the wrong way)."""
    with_colour = [_red_side(1.0, np.random.default_rng(s)) for s in range(4)]
    without = [_red_side(0.0, np.random.default_rng(s)) for s in range(4)]
    assert min(min(r) for r in with_colour) > 0.2
    assert sum(min(r) < -0.2 for r in without) >= 2


# -------------------------------------------------------------------- the whole backend

def test_whole_backend_with_tiny_models(tiny_pipes):
    partial, _, ground = _vehicle(5, "side")
    cfg = GenPCConfig.model_validate(TINY)
    done = GenPCCompleter(cfg, image_pipe=tiny_pipes[0], shape_pipe=tiny_pipes[1]).complete(partial, ground=ground)
    n = len(partial)
    np.testing.assert_array_equal(done.points[:n], partial)  # every observed point, first, unchanged
    assert not done.generated[:n].any() and done.generated[n:].all() and done.n_generated > 100
    assert (done.rule[n:] == RULE_GENERATIVE).all()
    assert np.isfinite(done.points).all() and done.points[n:, 1].min() >= ground
    assert ((done.confidence >= 0) & (done.confidence <= 1)).all() and (done.confidence[:n] == 1).all()
    info = done.info
    assert set(info["stage_seconds"]) == {"depth_prompt", "depth_to_image", "image_to_3d", "fusion"}
    assert info["gpu_peak_mb"] is None and info["device"] == "cpu" and info["seen"] > 0.5 * n


def test_backend_loads_its_models_from_folders(tiny_pipes, tmp_path):
    """The real loading code (``from_pretrained``, offline) on saved tiny models."""
    cfg = GenPCConfig.model_validate(tiny_genpc.saved(tmp_path, *tiny_pipes))
    from zvec_core.preflight import genpc_ready

    rows = {r.name: r.detail for r in genpc_ready(cfg)}
    assert rows["genpc Shap-E"].endswith(str(tmp_path / "shap-e")) and rows["device"].startswith("cpu")
    partial, _, ground = _vehicle(2, "orbit")
    loaded = GenPCCompleter(cfg)
    done = loaded.complete(partial, ground=ground)
    np.testing.assert_array_equal(done.points[: len(partial)], partial)
    assert loaded.depth_to_image._pipe.scheduler.__class__.__name__ == "EulerAncestralDiscreteScheduler"


def test_missing_weights_and_gpu_say_what_to_get(tmp_path, monkeypatch):
    from huggingface_hub import constants

    from zvec_core.preflight import genpc_ready

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hf"))
    cfg = GenPCConfig.model_validate({**TINY, "shape": {"model": str(tmp_path / "nothing")}})
    with pytest.raises(ModelUnavailableError, match="zvec models fetch genpc") as err:
        GenPCCompleter(cfg).image_to_3d.load()
    assert str(tmp_path / "nothing") in str(err.value)
    with pytest.raises(ModelUnavailableError) as err:
        genpc_ready(GenPCConfig())
    line = str(err.value)
    assert "\n" not in line and "stabilityai/stable-diffusion-xl-base-1.0" in line and "openai/shap-e-img2img" in line
    import torch

    if not torch.cuda.is_available():
        assert "a GPU" in line
        with pytest.raises(ModelUnavailableError, match="needs a GPU"):
            GenPCCompleter(GenPCConfig()).complete(np.random.default_rng(0).random((100, 3)))
