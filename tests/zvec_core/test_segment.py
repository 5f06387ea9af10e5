"""BEV rasteriser, classical segmenter, SAM 3 backend (tiny random model), filter, scoring."""

from __future__ import annotations

import numpy as np
import pytest

from zvec_core.bev import gather_csr, leveling_rotation, pseudo_colour, rasterize
from zvec_core.config import FilterConfig, SegmentConfig, Sam3SegmenterConfig, load_config
from zvec_core.errors import ConfigError, ModelUnavailableError
from zvec_core.instances import check, instance_stats, lift_and_filter
from zvec_core.metrics import instance_scores
from zvec_core.preprocess import Plane, preprocess
from zvec_core.segment import get_segmenter
from zvec_core.segment._classical import _row_ends, distance_to_background
from zvec_core.segment._sam3 import Sam3Segmenter, _crop, merge_masks, tile_origins
from zvec_core.synth import CLASSES, GarageConfig, make_garage

FLAT = Plane(normal=(0.0, 0.0, 1.0), d=0.0)


@pytest.fixture(scope="module")
def segmented(small_garage):
    cleaned, rec = preprocess(small_garage.cloud)
    bev = rasterize(cleaned.xyz, rec.ground)
    return small_garage, cleaned, rec, bev


def test_inverse_map_is_exact(rng):
    xyz = rng.random((20_000, 3)) * [7.0, 5.0, 2.0]
    bev = rasterize(xyz, FLAT, resolution=0.05)
    # every point in exactly one pixel, and it is the pixel its coordinates fall in
    assert bev.count.sum() == len(xyz)
    np.testing.assert_array_equal(np.sort(bev.indices), np.arange(len(xyz)))
    r, c = np.divmod(bev.pixel_of, bev.shape[1])
    xy = bev.pixel_xy(r, c)
    assert np.all(np.abs(xy - xyz[:, :2]) <= 0.025 + 1e-9)
    for p in rng.choice(np.flatnonzero(bev.count.ravel()), 50):
        members = bev.indices[bev.indptr[p] : bev.indptr[p + 1]]
        np.testing.assert_array_equal(np.sort(members), np.flatnonzero(bev.pixel_of == p))
    full = bev.points_of(np.ones(bev.shape, bool))
    np.testing.assert_array_equal(np.sort(full), np.arange(len(xyz)))
    # max height per pixel equals a brute-force reduction
    p = np.flatnonzero(bev.count.ravel())[7]
    assert bev.height.ravel()[p] == pytest.approx(xyz[bev.pixel_of == p, 2].max(), abs=1e-6)


def test_lifting_a_partial_mask_matches_brute_force(rng):
    xyz = rng.random((5000, 3)) * [3.0, 3.0, 1.0]
    bev = rasterize(xyz, FLAT, resolution=0.1)
    mask = rng.random(bev.shape) < 0.3
    got = np.sort(bev.points_of(mask))
    want = np.flatnonzero(mask.ravel()[bev.pixel_of])
    np.testing.assert_array_equal(got, want)
    assert len(gather_csr(bev.indptr, bev.indices, np.zeros(0, np.int64))) == 0


def test_pseudo_colour_matches_the_paper():
    h = np.array([[0.05, 1.025, 2.0, np.nan]], dtype=np.float32)
    rgb = pseudo_colour(h, (0.05, 2.0))
    assert rgb[0, 0].tolist() == [0, 128, 255]  # z̄ = 0 → (0, .5, 1)
    np.testing.assert_allclose(rgb[0, 1], [127.5, 128, 127.5], atol=0.6)  # z̄ = .5
    assert rgb[0, 2].tolist() == [255, 128, 0]  # z̄ = 1 → (1, .5, 0)
    assert rgb[0, 3].tolist() == [0, 0, 0]  # empty


@pytest.fixture(scope="module")
def filtered(segmented):
    """The masks of the small garage and the filter's instances, worked on in two threads."""
    g, cleaned, rec, bev = segmented
    masks = get_segmenter(SegmentConfig()).segment(bev)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("ZVEC_WORKERS", "2")
        return masks, lift_and_filter(cleaned.xyz, bev, masks, rec.ground)


def test_the_filter_gives_the_same_instances_on_one_thread_and_on_two(segmented, filtered, monkeypatch):
    """The filter works on the masks and the accepted instances in ``worker_threads()``
    threads; each piece's work is its own, so one thread and two give the same instances,
    reasons, statistics and confidences."""
    g, cleaned, rec, bev = segmented
    masks, two = filtered
    monkeypatch.setenv("ZVEC_WORKERS", "1")
    one = lift_and_filter(cleaned.xyz, bev, masks, rec.ground)
    assert len(one) == len(two) and sum(i.accepted for i in one) >= 8
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a.indices, b.indices)
        assert (a.id, a.accepted, a.reason, a.confidence, a.stats) == (b.id, b.accepted, b.reason, b.confidence, b.stats)
    assert any(i.stats.off_surface for i in one if i.accepted)  # (the ghost pass ran)


def test_an_instance_reads_the_statistics_of_the_points_it_keeps(segmented, filtered):
    """The ghost pass gives an accepted instance's returns off its surface back to the
    background; its length, width, height and confidence are then those of what it keeps."""
    from zvec_core.config import FilterConfig
    from zvec_core.instances import instance_stats, vehicle_confidence

    g, cleaned, rec, bev = segmented
    _, found = filtered
    ghosted = [i for i in found if i.accepted and i.stats.off_surface]
    assert len(ghosted) >= 5
    for i in ghosted:
        fresh = instance_stats(cleaned.xyz[i.indices], rec.ground, FilterConfig())
        assert i.stats == fresh.model_copy(update={"view": i.stats.view, "detached": i.stats.detached,
                                                   "off_surface": i.stats.off_surface, "inside": i.stats.inside})
        assert i.confidence == vehicle_confidence(i.stats, FilterConfig())
        assert fresh.n_points == len(i.indices)


def test_rasteriser_levels_a_tilted_ground(rng):
    n = np.array([0.03, -0.02, 1.0])
    n /= np.linalg.norm(n)
    rot = leveling_rotation(n)
    np.testing.assert_allclose(rot @ n, [0, 0, 1], atol=1e-12)
    pts = rng.random((2000, 3)) * [4, 4, 0] + [0, 0, 1.0]  # 1 m above a levelled floor
    world = pts @ rot  # undo the levelling: tilted scene
    bev = rasterize(world, Plane(normal=tuple(n), d=0.0), band=(0.0, 2.0))
    assert np.nanmax(np.abs(bev.height - 1.0)) < 1e-9


def test_classical_segmenter_on_a_garage(segmented):
    g, cleaned, rec, bev = segmented
    masks = get_segmenter(SegmentConfig()).segment(bev)
    inst = lift_and_filter(cleaned.xyz, bev, masks, rec.ground)
    accepted = [cleaned.index[i.indices] for i in inst if i.accepted]
    s = instance_scores(accepted, g.label, domain=cleaned.index)
    assert s["recall"] >= 0.9 and s["precision"] >= 0.9, s
    assert s["mean_iou"] > 0.9
    # the tightest neighbours (tight_gap apart, side by side) came out as two instances,
    # each matched on its own
    rows: dict = {}
    for v in g.vehicles:
        if v["bay_style"] != "angled":
            rows.setdefault(v["row"], []).append(v)
    tight = []
    for row in rows.values():
        row.sort(key=lambda v: v["center"][0])
        for a, b in zip(row, row[1:]):
            gap = abs(b["center"][0] - a["center"][0]) - (a["width"] + b["width"]) / 2
            if abs(abs(a["yaw_deg"]) - 90) < 5 and abs(abs(b["yaw_deg"]) - 90) < 5:
                tight.append((gap, a["id"], b["id"]))
    gap, a, b = min(tight)
    assert gap == pytest.approx(g.config.tight_gap, abs=0.02)
    matched = {truth: pred for pred, truth, _ in s["matches"]}
    assert a in matched and b in matched and matched[a] != matched[b]


def test_filter_rejects_pillars_and_clutter_keeps_vans(segmented):
    from scipy import ndimage as ndi

    g, cleaned, rec, bev = segmented
    classes = g.cls[cleaned.index]
    cfg = FilterConfig()
    verdicts = {}
    for name in ("pillar", "clutter"):  # each object = a connected blob of its pixels
        mask = np.zeros(bev.shape, bool)
        mask.ravel()[bev.pixel_of[classes == CLASSES[name]]] = True
        blobs, n = ndi.label(ndi.binary_dilation(mask, iterations=2))
        assert n >= 2, name
        for k in range(1, n + 1):
            idx = bev.points_of(blobs == k)
            idx = idx[classes[idx] == CLASSES[name]]
            verdicts.setdefault(name, []).append(check(instance_stats(cleaned.xyz[idx], rec.ground, cfg), cfg))
    assert all(v is not None for v in verdicts["pillar"] + verdicts["clutter"]), verdicts
    vg = make_garage(GarageConfig(seed=8, size=(16.0, 10.0), cars=5, points=400_000,
                                  body_types=("van",), surface_density=20))
    vclean, vrec = preprocess(vg.cloud)
    vlabels = vg.label[vclean.index]
    for v in vg.vehicles:
        idx = np.flatnonzero(vlabels == v["id"])
        stats = instance_stats(vclean.xyz[idx], vrec.ground, cfg)
        assert check(stats, cfg) is None and stats.height > 1.8, stats
    # and nothing the segmenter accepts is mostly pillar or clutter
    for i in lift_and_filter(cleaned.xyz, bev, get_segmenter().segment(bev), rec.ground):
        cls = np.bincount(classes[i.indices], minlength=8).argmax()
        assert not i.accepted or cls == CLASSES["vehicle"], i.stats


def test_filter_reasons_and_stats(rng):
    cfg = FilterConfig()
    # a 0.5 × 0.5 × 2 m pillar: tall, dense, vertical — only its footprint rejects it
    pillar = np.c_[rng.random((3000, 2)) * 0.5, rng.random(3000) * 1.95 + 0.05]
    stats = instance_stats(pillar, FLAT, cfg)
    assert check(stats, cfg) == f"length {stats.length:.2f} m < l_min 1.5 m"
    cone = np.c_[rng.random((1000, 2)) * 0.36, rng.random(1000) * 0.7]
    assert check(instance_stats(cone, FLAT, cfg), cfg).startswith("height 0.70 m < h_min")
    van = np.c_[rng.random((5000, 2)) * [5.2, 2.0], rng.random(5000) * 1.95]
    stats = instance_stats(van, FLAT, cfg)
    assert check(stats, cfg) is None and stats.length == pytest.approx(5.2, abs=0.05)
    assert check(instance_stats(van[:100], FLAT, cfg), cfg) == "points 100 < n_min 300"
    flat = np.c_[rng.random((3000, 2)) * [4, 2], 1.4 + rng.random(3000) * 0.05]
    assert "σ_z" in check(instance_stats(flat, FLAT, cfg), cfg)  # a flat slab at 1.4 m
    low = np.c_[rng.random((3000, 2)) * [4, 2], np.r_[np.full(2500, 0.2), np.full(500, 1.3)]]
    assert check(instance_stats(low, FLAT, cfg), cfg).startswith("elevated fraction 0.17")


def test_tiles_cover_the_image():
    for size in (100, 1008, 1500, 3000):
        starts = tile_origins(size, 1008, 160)
        covered = np.zeros(size, bool)
        for s in starts:
            covered[s : s + 1008] = True
        assert covered.all() and starts[0] == 0
        assert all(b - a <= 1008 - 160 for a, b in zip(starts, starts[1:]))


def test_masks_split_by_a_tile_edge_merge_and_neighbours_do_not():
    car = np.zeros((100, 300), bool)
    car[40:80, 100:200] = True
    left = car.copy()
    left[:, 150:] = False  # the part one tile saw
    other = np.zeros_like(car)
    other[40:80, 210:290] = True
    masks = [_crop(m, 0, 0, s) for m, s in ((car, 0.9), (left, 0.8), (other, 0.7))]
    merged = merge_masks(masks, iou=0.5)
    assert len(merged) == 2
    assert sorted(m.area for m in merged) == [other.sum(), car.sum()]


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_sam3_end_to_end_with_a_tiny_random_model(segmented, tmp_path, monkeypatch):
    from .tiny_sam3 import tiny_sam3

    import torch

    torch.set_num_threads(1)
    g, cleaned, rec, bev = segmented
    model, processor = tiny_sam3()
    model.save_pretrained(tmp_path / "sam3")
    processor.save_pretrained(tmp_path / "sam3")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    cfg = load_config(SegmentConfig, {"backend": "sam3", "sam3": {
        "model": str(tmp_path / "sam3"), "tile": 256, "overlap": 64, "batch_size": 4,
        "score_threshold": 0.0, "min_area_px": 1}})
    segmenter = get_segmenter(cfg)  # loads through from_pretrained, the real path
    assert segmenter.device_and_dtype()[0].type == ("cuda" if torch.cuda.is_available() else "cpu")
    masks = segmenter.segment(bev)
    assert masks, "a random model at threshold 0 still proposes masks"
    n_tiles = len(tile_origins(bev.shape[0], 256, 64)) * len(tile_origins(bev.shape[1], 256, 64))
    assert n_tiles > 1
    for m in masks:
        assert m.mask.shape == bev.shape and m.mask.dtype == bool and m.source == "sam3"
        assert 0.0 <= m.score <= 1.0
    inst = lift_and_filter(cleaned.xyz, bev, masks, rec.ground)
    assert sum(len(i.indices) for i in inst) > 0


def test_sam3_without_weights_says_how_to_get_them(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    seg = Sam3Segmenter(Sam3SegmenterConfig(model=str(tmp_path / "no-such-model")))
    with pytest.raises(ModelUnavailableError, match="gated.*huggingface.co/facebook/sam3"):
        seg.load()


def test_bad_segment_configs():
    with pytest.raises(ConfigError, match="backend"):
        load_config(SegmentConfig, {"backend": "yolo"})
    with pytest.raises(ConfigError, match="overlap"):
        load_config(SegmentConfig, {"sam3": {"tile": 256, "overlap": 300}})
    with pytest.raises(ConfigError, match="l_max"):
        load_config(FilterConfig, {"l_min": 7.0})


def test_sam3_tiles_put_each_mask_back_where_its_tile_was(segmented):
    """The tiling, offsets and edge padding of the SAM 3 backend, through its real code: a
    stand-in model answers each tile with the mask of the pure-red pixels of that tile, and
    two red marks painted into the BEV (one across a tile seam, one in the last, padded tile)
    must come back where they were painted — swapped rows and columns, or an offset off by
    the overlap, would put them elsewhere."""
    import dataclasses
    import types

    import torch

    from zvec_core.config import Sam3SegmenterConfig
    from zvec_core.segment._sam3 import Sam3Segmenter

    _, _, _, bev = segmented
    rgb = bev.rgb.copy()
    h, w = rgb.shape[:2]
    marks = [(slice(150, 170), slice(180, 260)), (slice(h - 30, h - 5), slice(w - 50, w - 8))]
    for rs, cs in marks:
        rgb[rs, cs] = (255, 0, 0)
    painted = dataclasses.replace(bev, rgb=rgb)

    processor, model = _red_mask_standins()

    # overlap longer than the marks (as the default 160 px is longer than a car at 5 cm): one
    # tile sees each mark whole, and the pieces its neighbours saw merge into it
    cfg = Sam3SegmenterConfig(tile=128, overlap=96, batch_size=8, min_area_px=1, device="cpu",
                              dtype="float32")
    masks = Sam3Segmenter(cfg, model=model, processor=processor).segment(painted)
    assert len(masks) == 2  # the mark across a seam came back as one mask
    found = sorted((np.argwhere(m.mask).min(0).tolist(), np.argwhere(m.mask).max(0).tolist()) for m in masks)
    expected = sorted(([rs.start, cs.start], [rs.stop - 1, cs.stop - 1]) for rs, cs in marks)
    assert found == expected


def _red_mask_standins():
    """A SAM 3 stand-in (processor, model) answering each tile with one mask per pure-red
    object in it, as a model would."""
    import types

    import torch

    class Processor:
        def __call__(self, images, text, return_tensors):
            return {"pixel_values": torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float()}

        def post_process_instance_segmentation(self, outputs, threshold, mask_threshold, target_sizes):
            from scipy import ndimage as ndi

            out = []
            for px in outputs.pixels:  # one mask per red object in the tile, as a model would
                red = ((px[0] == 255) & (px[1] == 0) & (px[2] == 0)).numpy()
                lab, n = ndi.label(red)
                masks = torch.from_numpy(np.stack([lab == k for k in range(1, n + 1)])) if n else \
                    torch.zeros((0, *red.shape), dtype=torch.bool)
                out.append({"masks": masks, "scores": torch.full((n,), 0.9)})
            return out

    class Model:
        def __call__(self, pixel_values, **_):
            return types.SimpleNamespace(pixels=pixel_values)

        def to(self, **_):
            return self

        def eval(self):
            return self

    return Processor(), Model()


def test_sam3_masks_of_one_vehicle_are_merged_by_the_classical_refinement(segmented):
    """A vehicle the model answers as two masks (its front and rear halves, 10 cm apart: a
    roofless waist, a seam) comes back as one instance with the refinement every backend
    shares; two vehicles 1 m apart across stay two; without it, three masks."""
    import dataclasses

    from zvec_core.config import ClassicalSegmenterConfig, Sam3SegmenterConfig
    from zvec_core.segment._sam3 import Sam3Segmenter

    _, _, _, bev = segmented
    rgb = bev.rgb.copy()
    rgb[20:56, 20:63] = (255, 0, 0)  # 4.5 m × 1.8 m at 5 cm, cut 2 px wide at its waist
    rgb[20:56, 65:110] = (255, 0, 0)
    rgb[76:112, 20:110] = (255, 0, 0)  # another, 1 m beside it
    empty = np.full(bev.shape, np.nan)
    painted = dataclasses.replace(bev, rgb=rgb, height=empty, body_count=None)
    processor, model = _red_mask_standins()
    cfg = Sam3SegmenterConfig(tile=256, overlap=64, min_area_px=1, device="cpu", dtype="float32")
    raw = Sam3Segmenter(cfg, model=model, processor=processor).segment(painted)
    assert len(raw) == 3
    refined = Sam3Segmenter(cfg, model=model, processor=processor,
                            refine=ClassicalSegmenterConfig()).segment(painted)
    assert len(refined) == 2
    areas = sorted(int(m.mask.sum()) for m in refined)
    assert areas == [36 * 88, 36 * 90]
    assert all(m.score == pytest.approx(0.9) and m.source == "sam3" for m in refined)


def test_sam3_mask_of_a_nose_against_the_wall_loses_the_wall(segmented):
    """A vehicle parked nose to the wall, answered by the model as one mask with the wall's
    stretch beside its nose (the wall is elevated and touches it): the shared refinement
    takes the wall out of the mask, as the classical backend takes it out before it labels —
    the instance holds the car's pixels only; without the refinement it holds the wall's too."""
    import dataclasses

    from zvec_core.config import ClassicalSegmenterConfig, Sam3SegmenterConfig
    from zvec_core.segment._sam3 import Sam3Segmenter

    _, _, _, bev = segmented
    h, w = bev.shape
    assert w >= 300 and h >= 120
    height = np.full(bev.shape, np.nan, np.float32)
    height[100:104, 0:w] = 1.9  # a wall along the whole level, 20 cm thick
    height[10:100, 40:76] = 1.5  # a 4.5 m × 1.8 m car, nose at the wall
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[10:104, 40:76] = (255, 0, 0)  # the model's mask: the car and the wall beside its nose
    painted = dataclasses.replace(bev, rgb=rgb, height=height, body_count=None)
    processor, model = _red_mask_standins()
    cfg = Sam3SegmenterConfig(tile=256, overlap=64, min_area_px=1, device="cpu", dtype="float32")
    raw = Sam3Segmenter(cfg, model=model, processor=processor).segment(painted)
    assert len(raw) == 1 and raw[0].mask[100:104].any()
    refined = Sam3Segmenter(cfg, model=model, processor=processor,
                            refine=ClassicalSegmenterConfig()).segment(painted)
    assert len(refined) == 1
    m = refined[0].mask
    assert not m[100:104].any()  # not one wall pixel
    assert m[10:100, 40:76].all() and m.sum() == 90 * 36  # every car pixel, nothing else


def test_the_ends_of_each_row_of_pixels_hold_their_hull():
    # (the segmenter's rectangles and hulls are fitted to these few: OpenCV gives the same)
    import cv2

    rng = np.random.default_rng(0)
    for _ in range(300):
        shape = (int(rng.integers(1, 40)), int(rng.integers(1, 40)))
        mask = rng.random(shape) < rng.uniform(0.05, 1.0)
        if rng.random() < 0.3:  # a rotated bar: long straight edges, many collinear pixels
            rr, cc = np.indices(shape)
            mask = np.abs((rr - shape[0] / 2) * 0.6 - (cc - shape[1] / 2) * 0.8) < rng.uniform(1, 6)
        rc = np.argwhere(mask)
        ends = _row_ends(rc)
        assert len(ends) <= len(rc) and (len(rc) < 3 or len(ends) <= 2 * len(np.unique(rc[:, 0])))
        if len(rc) < 3:
            continue
        full, few = rc[:, ::-1].astype(np.float32), ends[:, ::-1].astype(np.float32)
        assert cv2.minAreaRect(full) == cv2.minAreaRect(few)
        assert np.array_equal(cv2.convexHull(full), cv2.convexHull(few))


def test_the_distance_to_background_is_scipys_exact_transform():
    # the watershed's markers read ties between distances: equal, not only close
    from scipy import ndimage as ndi

    rng = np.random.default_rng(3)
    for k in range(150):
        shape = (int(rng.integers(1, 90)), int(rng.integers(1, 90)))
        mask = rng.random(shape) < rng.uniform(0.3, 1.0)
        if k % 10 == 0:
            mask[:] = True  # no background at all
        if k % 10 == 1:  # one background pixel: distances up to the far corner
            mask[:] = True
            mask[int(rng.integers(shape[0])), int(rng.integers(shape[1]))] = False
        got = distance_to_background(mask)
        assert got.dtype == np.float64
        assert np.array_equal(got, ndi.distance_transform_edt(mask))
    far = np.ones((3, 1500), bool)  # distances past 1000 px: scipy's own answer
    far[:, 0] = False
    assert np.array_equal(distance_to_background(far), ndi.distance_transform_edt(far))


def test_the_pseudo_colour_is_made_when_first_read():
    # (the classical segmenter never reads it; the SAM 3 backend and the pictures do)
    import dataclasses

    rng = np.random.default_rng(0)
    bev = rasterize(rng.uniform([0, 0, 0.1], [6, 4, 1.9], (5000, 3)), Plane(normal=(0.0, 0.0, 1.0), d=0.0))
    assert bev.__dict__["_rgb"] is None
    rgb = bev.rgb
    assert rgb is bev.rgb and np.array_equal(rgb, pseudo_colour(bev.height, bev.band))
    painted = dataclasses.replace(bev, rgb=np.zeros_like(rgb))
    assert painted.rgb.sum() == 0 and bev.rgb is rgb
