"""Settings as data: one frozen pydantic model per stage, composed into the run config.

Each field carries its unit and, where the paper gives one, the paper's default (cited);
other defaults are ours and say why. The run config is written into the manifest and
hashed into cache keys, so every setting that changes a result lives here.
"""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .errors import ConfigError, FileAccessError, first_line


def worker_threads() -> int:
    """Threads for per-vehicle work in one process: ``ZVEC_WORKERS``, else one per core
    (in-process completions gain nothing from more). Not part of any result."""
    return int(os.environ.get("ZVEC_WORKERS") or os.cpu_count() or 2)


class _Stage(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class PlaneConfig(_Stage):
    """Ground/ceiling plane estimation (paper §Data Preprocessing: Z-histogram slicing +
    RANSAC on the lowest and highest dense slices)."""

    tile_size: float = Field(2.0, gt=0, description="m; xy tiles for the up-axis seeds")
    seed_percentile: float = Field(
        2.0, ge=0, le=50, description="%; per-tile low height percentile used as ground seed"
    )
    histogram_bin: float = Field(0.05, gt=0, description="m; height histogram bin width")
    dense_fraction: float = Field(
        0.1, gt=0, le=1, description="a slice is dense with ≥ this share of the fullest bin"
    )
    slab: float = Field(0.15, gt=0, description="m; half-thickness of the slab fitted around a slice")
    ransac_threshold: float = Field(0.02, gt=0, description="m; RANSAC inlier distance")
    ransac_iterations: int = Field(500, ge=10, description="RANSAC hypotheses")
    ransac_sample: int = Field(50_000, ge=100, description="points scored per hypothesis (subsample)")
    min_ceiling_coverage: float = Field(
        0.3, ge=0, le=1, description="share of floor tiles a ceiling must cover to count"
    )
    min_points: int = Field(100, ge=3, description="fewer points than this: no floor can be fitted")
    min_floor_points: int = Field(
        20, ge=3, description="points a height slice needs to count as dense (sparse scans)")
    min_floor_coverage: float = Field(
        0.25, ge=0, le=1,
        description="share of the scan's xy tiles the floor's inliers must cover; less is no floor "
        "(a single object, a facade, rolling terrain)")
    max_ceiling_angle_deg: float = Field(5.0, gt=0, le=45, description="°; ceiling ∥ ground check")
    min_ceiling_height: float = Field(2.1, gt=0, description="m above ground; lower slices are not a ceiling")
    seed: int = Field(0, description="RANSAC random seed (results are deterministic)")


class BandConfig(_Stage):
    """Height band measured from the fitted ground plane (not from absolute z)."""

    min_height: float = Field(
        0.05, ge=0, description="m; ε above ground: floor points and their noise go (ours: 5σ of 1 cm)"
    )
    max_height: float = Field(
        2.0, gt=0, description="m; paper: removes points above a vehicle height of 2 m"
    )
    roof_clearance: float = Field(
        0.15, ge=0, description="m; the points above the band kept aside for the roofs of vehicles "
        "taller than it (FilterConfig.roof_voxel) stop this far below the ceiling"
    )
    roof_max_height: float = Field(
        3.0, gt=0, description="m; ... and this high above the ground where no ceiling was found "
        "(the tallest vans are 2.8–3.0 m)"
    )

    @model_validator(mode="after")
    def _ordered(self):
        if self.max_height <= self.min_height:
            raise ValueError(
                f"max_height {self.max_height} m must exceed min_height {self.min_height} m"
            )
        return self


class DenoiseConfig(_Stage):
    """Decoupled denoising: ROR and SOR on a voxel-downsampled copy, outliers mapped back
    to the dense cloud by one bulk radius query (paper Eq. 1, intent). The paper gives no
    values; ours were chosen on synthetic garages with injected outliers (grid over voxel,
    SOR ratio, ROR radius/count; README "Preprocessing"): 10 cm voxels even out the
    scanner's range-dependent density, which is what makes a global SOR threshold work."""

    voxel_size: float = Field(0.1, gt=0, description="m; voxel of the downsampled copy")
    sor: bool = Field(True, description="run Statistical Outlier Removal")
    sor_neighbors: int = Field(20, ge=2, description="SOR k, the point itself included (= Open3D nb_neighbors)")
    sor_std_ratio: float = Field(3.0, gt=0, description="SOR: outlier if mean kNN distance > μ + ratio·σ")
    ror: bool = Field(True, description="run Radius Outlier Removal")
    ror_radius: float = Field(0.2, gt=0, description="m; ROR search radius")
    ror_min_points: int = Field(
        2, ge=0, description="ROR: outlier with fewer other points within the radius (= Open3D nb_points)"
    )
    expansion_radius: float = Field(
        0.05, gt=0, description="m; r of Eq. 1: dense points this close to a detected outlier go"
    )


class ClassicalSegmenterConfig(_Stage):
    """The weight-free BEV segmenter (ours): elevated-pixel mask, closing, hole filling,
    distance-transform watershed that over-splits, then merging of pieces whose union
    still fits one vehicle's footprint."""

    min_height: float = Field(0.3, ge=0, description="m; pixels whose top point is this high are 'elevated'")
    open_radius: float = Field(
        0.2, ge=0, description="m; structures thinner than 2r and longer than a vehicle are walls"
    )
    thin_close_radius: float = Field(
        0.05, ge=0, description="m; the elevated mask is closed by this before the opening that finds thin "
        "structures: the speckled footprint of a sparsely seen vehicle (2 cm range noise, far from the "
        "scanner) is then solid rather than thin — a row of such vehicles' ends flush across tight gaps "
        "was taken for a wall — while a wall stays a line (0: the raw mask)")
    close_radius: float = Field(
        0.15, ge=0, description="m; closing radius: bridges sparse returns, never a 0.4 m gap (≤ 2r)"
    )
    gap_min_length: float = Field(
        1.0, ge=0, description="m; a strip that closing bridged, this long and no wider than it can "
        "bridge, is the gap between two neighbours and is cut open again (0: never)")
    max_hole_area: float = Field(12.0, ge=0, description="m²; holes up to this (unseen roofs) are filled")
    min_roof_width: float = Field(
        0.7, ge=0, description="m; longer holes narrower than this are gaps between cars, not roofs"
    )
    min_area: float = Field(0.5, ge=0, description="m²; smaller blobs are dropped before splitting")
    peak_min_distance: float = Field(0.8, gt=0, description="m; spacing of watershed markers")
    peak_min_depth: float = Field(
        0.1, gt=0, description="m; a marker must lie this deep inside the blob (distance transform)"
    )
    merge_max_length: float = Field(6.0, gt=0, description="m; merged footprint length limit")
    merge_max_width: float = Field(2.6, gt=0, description="m; merged footprint width limit (two cars side by side are ≥ 3.8 m)")
    merge_max_gap: float = Field(1.5, ge=0, description="m; pieces farther apart are never merged")
    merge_min_fill: float = Field(
        0.4, ge=0, le=1, description="merged pieces must fill this share of their footprint box"
    )
    merge_free_width: float = Field(
        2.2, ge=0, description="m; unions up to this wide (one car, mirrors included) merge freely")
    merge_max_widen: float = Field(
        0.35, ge=0, description="m; a merge may widen the wider piece by this much at most (two cars "
        "side by side 0.15 m apart widen it by ≥ 1.7 m)")
    merge_sliver_width: float = Field(
        1.3, ge=0, description="m; two pieces both narrower than this (the two sides of a ring whose "
        "roof was not seen) may merge side by side")
    reassign_strays: bool = Field(
        True, description="a part of an instance that its own points do not join to the rest of it, "
        "but do join to a neighbouring instance, goes to that neighbour (the side of a car seen "
        "through the gap, which closing gave to the car beside it)")
    unite_bodies: bool = Field(
        True, description="a car's lower body (its returns at 0.3–0.85 m, one connected piece) that two "
        "instances cut, each mostly something else, becomes an instance of its own (the segmenter's cut "
        "crossed a car, not the gap beside it); pieces larger than one vehicle are left as they are")
    pillar_height: float = Field(
        1.85, ge=0, description="m; a pixel whose points reach this high and whose mean height is "
        "low (a column from the floor up) may be a pillar's")
    pillar_max_size: float = Field(
        1.0, ge=0, description="m; a solid block of such columns no larger than this across is a "
        "pillar, and its pixels are not a vehicle's (a van's side is a thin line of them)")


class Sam3SegmenterConfig(_Stage):
    """SAM 3 through Hugging Face transformers (text prompt; GPU workers)."""

    model: str = Field("facebook/sam3", description="model id or local path (gated weights)")
    download: bool = Field(
        False, description="fetch the weights from the Hugging Face Hub when they are not on this "
        "machine (off: a run never downloads; `zvec models fetch sam3` does)")
    prompt: str = Field("car", description="text prompt (paper: 'car')")
    device: str = Field("auto", description="'auto' (cuda if available), 'cuda', 'cpu', …")
    dtype: Literal["auto", "float32", "float16", "bfloat16"] = Field(
        "auto", description="'auto': bfloat16 on GPU, float32 on CPU"
    )
    tile: int = Field(1008, ge=64, description="px; tile edge fed to the model (SAM 3 input 1008)")
    overlap: int = Field(160, ge=0, description="px; tile overlap (≥ one car length at 5 cm is 100 px)")
    batch_size: int = Field(4, ge=1, description="tiles per forward pass")
    score_threshold: float = Field(0.5, ge=0, le=1, description="keep masks scoring above (object × presence)")
    mask_threshold: float = Field(0.5, ge=0, le=1, description="mask logit probability threshold")
    merge_iou: float = Field(0.5, gt=0, le=1, description="masks from different tiles with IoU ≥ this merge")
    min_area_px: int = Field(50, ge=0, description="drop masks smaller than this")
    refine: bool = Field(
        True, description="merge masks that are pieces of one vehicle and give strays to their neighbour, "
        "with the classical backend's code and its [segment.classical] settings")

    @model_validator(mode="after")
    def _overlap(self):
        if self.overlap >= self.tile:
            raise ValueError(f"overlap {self.overlap} px must be smaller than tile {self.tile} px")
        return self


class SegmentConfig(_Stage):
    backend: Literal["classical", "sam3"] = Field("classical", description="segmenter backend")
    resolution: float = Field(0.05, gt=0, description="m; BEV grid Δr (paper default 5 cm)")
    classical: ClassicalSegmenterConfig = ClassicalSegmenterConfig()
    sam3: Sam3SegmenterConfig = Sam3SegmenterConfig()


class FilterConfig(_Stage):
    """Geometric filter, paper Eq. 2 (n_min, h_min ≤ H ≤ h_max, L ≤ l_max, ρ ≥ τ_ratio,
    σ_z ≥ τ_std); the paper prints no values — ours suit cars, vans and pickups. We add
    l_min: Eq. 2 alone keeps a pillar (tall, many points, vertical spread)."""

    n_min: int = Field(300, ge=1, description="minimum points")
    h_min: float = Field(1.25, ge=0, description="m; lowest allowed top height (cars are ≥ 1.4 m but "
                         "for a few sports cars; trolleys, motorcycles, bins, cones, pallets top out "
                         "at 1.0–1.15 m)")
    h_max: float = Field(2.3, gt=0, description="m; highest allowed top height")
    l_min: float = Field(1.5, ge=0, description="m; shortest allowed footprint length (ours; rejects pillars)")
    l_max: float = Field(6.5, gt=0, description="m; longest allowed footprint length")
    w_min: float = Field(
        1.3, ge=0, description="m; narrowest allowed footprint (ours): one side of a car, a wall "
        "stretch, a row of motorcycles are narrower; the narrowest cars are 1.6 m")
    w_max: float = Field(
        2.7, gt=0, description="m; widest allowed footprint (ours): a 2.1 m van with its mirrors is "
        "2.5 m; two cars side by side are ≥ 3.3 m")
    end_pair_max_depth: float = Field(
        2.5, gt=0, description="m; a piece at least two vehicle widths long and shallower than this may be the ends of "
        "two vehicles side by side (long vans nose out, seen from the aisle): it is parted at an empty gap "
        "(2.0 → 2.5 m on the four-row development levels with 0.15–0.2 m gaps: 139 → 141 of 149 found, "
        "false instances 9 → 8, the other development sets unchanged)")
    end_pair_gap: float = Field(
        0.10, ge=0, le=1, description="the gap that parts such a piece: its emptiest 5 cm slice holds at most this share "
        "of the median slice's points (pieces wider than w_max: 0.15; on the --tight development set 0.02 / 0.10 / 0.15 "
        "found 142 / 144 / 144 of 151 vehicles with 3 / 2 / 3 false instances)")
    join_max_gap: float = Field(
        1.6, ge=0, description="m; two pieces this close whose union is a vehicle along its row, with "
        "nothing between them, are joined (a middle-row vehicle seen at both ends; 0: never)")
    join_max_row_angle: float = Field(
        20.0, ge=0, le=90, description="degrees; the joined pieces' long axis must lie within this of "
        "the whole vehicles' around them (two neighbours' ends side by side lie across it)")
    join_max_between: float = Field(
        0.10, ge=0, description="the space between joined pieces may hold at most this share of their "
        "points at body height (an unseen middle is empty; a wall between two vehicles is not)")
    row_gap: float = Field(
        0.1, ge=0, description="m; a piece whose lower body (returns at 0.3–0.85 m) leaves an empty gap "
        "this wide across the row is two neighbours and is parted there (0 = never)")
    detach_voxel: float = Field(
        0.08, ge=0, description="m; an accepted instance's connected parts (voxels this size) that are lower "
        "than its vehicle and mostly outside its footprint — a pallet, a trolley, a motorcycle or a low wall "
        "joined to it in the BEV — go back to the background, and so do slivers of a neighbour beside it "
        "(a thin part, or what lies beyond a narrow empty gap across its footprint); 0 = never")
    ghost_voxel: float = Field(
        0.05, ge=0, description="m; an accepted instance's returns alone in a voxel this size are tested "
        "against the surface their 10 nearest neighbours show, and those off it by more than two point "
        "spacings — ghost returns from behind glass — go back to the background (0 = never)")
    take_inside: bool = Field(
        True, description="the returns of BEV pixels no mask holds inside an accepted vehicle's footprint "
        "are its own — the segmenter's pillar rule takes columns of points down a van's side or a tall car's "
        "glass for a pillar's and leaves them out — and join it, unless their group of pixels stands on the "
        "floor (a pillar's, a wall's: no vehicle body does)")
    shell_gap: float = Field(
        0.15, ge=0, description="m; inside an accepted vehicle's footprint (0.25 m in from its sides, 0.15 m "
        "from its ends) and above 0.35 m, a return with this much empty height over it in its 0.1 m "
        "column lies under the vehicle's shell — seen through the glass, a ghost — and goes back to the "
        "background (0 = never; a roof rack or a bicycle on the roof hides the roof under it this way)")
    min_relative_density: float = Field(
        0.2, ge=0, lt=1, description="an accepted instance seen in full with fewer returns per m² of footprint "
        "than this share of the median of the scene's accepted instances is fragments, not a vehicle (0 = never)")
    end_view_min_depth: float = Field(
        0.9, ge=0, description="m; a vehicle seen at one end only (as wide as a vehicle, shallower "
        "than w_min) is kept from this depth on — its end face with the bonnet or rear window "
        "behind it; shallower it is an end face only or part of a vehicle found elsewhere, unless it "
        "stands alone (end_view_alone_min_depth). Kept "
        "as measured: its length is unknown, so nothing is generated")
    end_view_alone_min_depth: float = Field(
        0.5, ge=0, description="m; an end view shallower than end_view_min_depth is kept from this depth on "
        "when it stands alone: no other piece within end_view_alone_gap in front of or behind it (a "
        "part of a vehicle found in another piece has that piece right behind it; a vehicle whose end "
        "alone the aisle saw has nothing there)")
    end_view_alone_gap: float = Field(
        1.5, ge=0, description="m; how far in front of and behind a shallow end view another piece's "
        "returns make it part of a vehicle rather than one alone")
    max_aspect: float = Field(
        4.0, gt=1, description="longest allowed length / width (ours; a 6 m × 2.1 m van is 2.9)")
    roof_voxel: float = Field(
        0.1, ge=0, description="m; an accepted vehicle that reaches the top of the height band takes back "
        "the points above the band in its footprint's columns that are joined to its top through occupied "
        "voxels this size — the roof of a vehicle taller than the band (a duct or a sign over it, with air "
        "between, is not joined); 0 = never")
    elevated_height: float = Field(0.5, ge=0, description="m; a point is 'elevated' above this height")
    tau_ratio: float = Field(0.3, ge=0, le=1, description="minimum share of elevated points ρ")
    tau_std: float = Field(0.15, ge=0, description="m; minimum vertical standard deviation σ_z")

    @model_validator(mode="after")
    def _ranges(self):
        if self.h_max <= self.h_min:
            raise ValueError(f"h_max {self.h_max} m must exceed h_min {self.h_min} m")
        if self.l_max <= self.l_min:
            raise ValueError(f"l_max {self.l_max} m must exceed l_min {self.l_min} m")
        if self.w_max <= self.w_min:
            raise ValueError(f"w_max {self.w_max} m must exceed w_min {self.w_min} m")
        return self


class NormalizeConfig(_Stage):
    """Which steps of the canonical chain to apply (all on: the paper's full chain)."""

    input_frame: Literal["z_up", "y_up"] = Field("z_up", description="up axis of the input clouds")
    axis_change: bool = Field(True, description="Z-up → Y-up (paper R_{z→y})")
    center: bool = Field(True, description="centroid centring")
    orient: bool = Field(True, description="PCA heading, 90° check, +X sign, l_x ≥ l_z")
    refine_heading: bool = Field(True, description="snap the PCA heading to the minimum-area rectangle (ours)")
    recenter: bool = Field(True, description="bounding-box recentring")
    scale: bool = Field(True, description="divide by the largest bounding-box extent")


class PriorConfig(_Stage):
    """The weight-free vehicle-prior completer (ours): symmetry + parametric body."""

    symmetry: bool = Field(True, description="mirror observed points about the estimated symmetry plane")
    body: bool = Field(True, description="fit a parametric body and sample its unobserved surface")
    end_faces: bool = Field(
        True, description="a vehicle seen from one side: take the symmetry plane from its end faces where seen across"
    )
    crown_edge: bool = Field(
        True, description="a view that stops at the roof's full height across the width (the roof's crown, on the "
        "centre line, at its edge) takes the symmetry plane there"
    )
    symmetry_max_residual: float = Field(
        0.01, gt=0, description="canonical units; accept a symmetry plane whose mirrored points lie this close"
    )
    coverage_radius: float = Field(
        0.008, gt=0, description="canonical units; a surface point within this of the observed is observed"
    )
    density_k: int = Field(8, ge=2, description="neighbours for the observed spacing (generated density matches it)")
    max_points: int = Field(20000, ge=100, description="cap on generated points per vehicle (their spacing never finer than a surface of this many)")
    target_points: int = Field(
        32768, ge=100,
        description="generated points are never sparser than a surface of this many (so that the 16 384-point "
        "evaluation sample of a sparse input's completion is as even as a dense one's)",
    )
    clean: bool = Field(
        True, description="leave returns off the surface (ghosts behind glass, mixed edge returns) out of the fit; "
        "every measured point stays in the output"
    )
    clean_k: int = Field(16, ge=3, description="neighbours whose plane a point is measured against")
    clean_max_spacing: float = Field(
        0.02, gt=0, description="canonical units; no outlier pass on an observation sparser than this (two spacings "
        "beyond the 16 cm a ghost lies off the glass, median, tune split; robustness from 1 %, tune, all six "
        "families, 71 vehicles: F@5cm 0.571 -> 0.587, from 10 % and 100 % unchanged; 0.015 / 0.0175 / 0.03 the same "
        "within 0.002)"
    )
    clean_off_plane: float = Field(2.0, gt=0, description="in observed spacings: a point farther off its neighbours' plane is left out of the fit")
    clean_isolation: float = Field(3.0, gt=1, description="a point whose mean distance to its neighbours is this many times theirs to their own is left out of the fit")
    conform: bool = Field(True, description="move body samples along their normal onto the surface the nearby observation shows")
    conform_sigma: float = Field(5.0, gt=0, description="reach of an observed point's pull (Gaussian σ), in point spacings (the larger of observed and generated)")
    conform_max_sigma: float = Field(0.05, gt=0, description="canonical units; the most that reach may be")
    conform_cap: float = Field(0.03, gt=0, description="canonical units; observed points farther off the body do not pull (mirrors, clutter)")
    fit_iterations: int = Field(20, ge=1, description="most least-squares evaluations of the body fit")
    min_confidence: float = Field(
        0.0, ge=0, le=1,
        description="generate no point whose confidence (README: Completion) is below this: 0.4 keeps no body "
        "sample more than ~0.14 (65 cm on a 4.6 m car) from the evidence, nor a point mirrored about a guessed "
        "plane beyond ~0.15 (tune split, "
        "2026-12-17: generated P@5cm 0.66 -> 0.72 at the same F@5cm; cut ends recall@1% 0.14 -> 0.06, cut sides "
        "0.61 -> 0.53)",
    )
    faded_end_reach: float = Field(
        0.25, ge=0.0, description="past an end the view fades out towards, where the length is a guess, generate "
        "only where the fitted body reaches at least this share of the view's length beyond its last point (an end "
        "where the view stops abruptly, as one cut off by an occluder does, is always extended): a short guess past "
        "a fade is mostly wrong, a long one says much of the vehicle is unseen; 0 extends every end, a large value "
        "none past its first 1.5 % of the length (2026-12-25, 0.25 against 0: generated P@5cm label-cut report "
        "0.680 -> 0.731, F@5cm 0.754 -> 0.763, CD-L1 0.40x -> 0.42x; README, Completion)"
    )
    seed: int = Field(0, description="random seed (sampling)")


class GenPCViewConfig(_Stage):
    """GenPC's depth prompting (its configs/config_lidar.yaml; NOTES.md): the camera that
    sees most of the partial on a Fibonacci sphere, a depth map from it, holes inpainted."""

    views: int = Field(1024, ge=4, description="cameras on the Fibonacci sphere (GenPC: 1024)")
    distance: float = Field(1.6, gt=0, description="canonical units; camera distance from the centre (GenPC: 1.6)")
    fov: float = Field(49.1, gt=0, lt=180, description="degrees; vertical field of view (GenPC: 49.1)")
    min_elevation: float = Field(
        0.0, ge=-90, lt=90, description="degrees; no camera below this (GenPC uses the whole sphere; under a "
        "car is the ground, and a depth ControlNet asked for a car seen from beneath draws none)")
    hpr_points: int = Field(10000, ge=100, description="farthest-point samples the view search runs on (GenPC: 10 000)")
    hpr_radius: float = Field(100.0, gt=0, description="Open3D hidden_point_removal radius (GenPC: 100 for cars)")
    resolution: int = Field(256, ge=16, description="px; depth map edge (GenPC: 256)")
    padding: float = Field(0.15, ge=0, lt=0.5, description="fraction of the image left empty on each side (GenPC: 0.15)")
    point_size: int = Field(2, ge=1, description="px; splat radius of a point in the depth map (GenPC: 2)")
    mask_pixel_rate: int = Field(2, ge=1, description="holes: pixels within point_size × this of a point but not painted (GenPC: 2)")
    inpaint: Literal["ns", "telea"] = Field("ns", description="cv2 inpainting: Navier–Stokes (GenPC's default) or Telea")
    inpaint_radius: int = Field(2, ge=1, description="px; cv2 inpainting radius (GenPC: 2)")


class GenPCImageConfig(_Stage):
    """Depth → image: SDXL with a depth ControlNet (GenPC's ``controlnet`` option,
    tools/controlnet_depth.py: EulerAncestral scheduler, 30 steps, fp16-fixed VAE)."""

    model: str = Field("stabilityai/stable-diffusion-xl-base-1.0", description="SDXL base: Hub id or local folder")
    controlnet: str = Field("xinsir/controlnet-depth-sdxl-1.0", description="depth ControlNet: Hub id or local folder")
    vae: str | None = Field("madebyollin/sdxl-vae-fp16-fix", description="VAE (SDXL's own overflows in fp16); none: the base model's")
    revision: str | None = Field(None, description="Hub revision of all three (none: main)")
    prompt: str = Field("a photo of a car, 3d model, high resolution, highly detailed, realistic, clean look, no shadow, white background",
                        description="text prompt (GenPC: 'A photo of {category}, 3d model, …')")
    negative_prompt: str = Field("lowres, cropped, worst quality, low quality, blurry, multiple objects",
                                 description="negative prompt")
    steps: int = Field(30, ge=1, description="denoising steps (GenPC: 30)")
    guidance: float = Field(5.0, ge=0, description="classifier-free guidance scale (diffusers' SDXL default 5.0)")
    conditioning_scale: float = Field(1.0, ge=0, description="ControlNet conditioning scale (GenPC: 1.0)")
    resolution: int = Field(1024, ge=32, description="px; generated image edge (SDXL's native size; multiple of 8)")
    foreground_tolerance: float = Field(
        0.12, gt=0, lt=1, description="a pixel whose colour is this far (RGB, 0–1) from the border's is foreground")


class GenPCShapeConfig(_Stage):
    """Image → 3D: Shap-E image-to-3D through diffusers (``ShapEImg2ImgPipeline``, on the
    registry with the rest of the stack; Hunyuan3D-2 and TRELLIS need packages or code
    from outside it — README: GenPC backend)."""

    model: str = Field("openai/shap-e-img2img", description="Shap-E image-to-3D: Hub id or local folder")
    revision: str | None = Field(None, description="Hub revision (none: main)")
    steps: int = Field(64, ge=1, description="denoising steps (diffusers' Shap-E example: 64)")
    guidance: float = Field(3.0, ge=0, description="guidance scale (diffusers' Shap-E example: 3.0)")
    grid: int = Field(128, ge=8, description="SDF grid edge the mesh is extracted from (diffusers: 128)")
    points: int = Field(50000, ge=100, description="points sampled on the generated mesh (with its colours)")
    up_axis: Literal["x", "y", "z"] = Field("z", description="the generated object's up axis (Shap-E: z)")


class GenPCFusionConfig(_Stage):
    """Geometry-preserving fusion (paper Eq. 3; GenPC's reg_xyz.py): yaw starts × isotropic
    scales with ICP, then a per-axis scale grid, then keep every observed point and add
    generated ones only where the partial has none nearby."""

    yaw_starts: int = Field(4, ge=1, description="yaw starts of the pose search (GenPC: 4)")
    scales: tuple[float, float, int] = Field((0.8, 1.5, 11), description="isotropic scale search: low, high, count (GenPC: 0.8–1.5, 11)")
    icp_starts: int = Field(
        48, ge=1, description="ICP runs from this many of the yaw × scale × placement starts, those of lowest cost "
        "before ICP (ours; GenPC runs ICP from every start: on the five synthetic views fed their true surface the same or a "
        "better fit, fusion 4× faster)")
    axis_scales: tuple[float, float, int] = Field((0.8, 1.2, 5), description="per-axis scale grid: low, high, count per axis (GenPC: 0.8–1.2; 10 there, 5 here: 125 ICPs)")
    axis_prior: float = Field(
        0.01, ge=0, description="weight of Σ log² of the per-axis scales in their cost (ours): an axis the partial "
        "does not pin down, such as a side view's width, keeps the generated shape's proportions")
    icp_distance: float = Field(0.075, gt=0, description="canonical units; ICP correspondence distance (GenPC: 0.075)")
    icp_voxel: float = Field(0.03, gt=0, description="canonical units; both clouds are thinned to this for the search (GenPC: 0.03)")
    inverse_weight: float = Field(
        0.0, ge=0, description="weight of the generated→partial Chamfer term (GenPC: 0.5; 0 here: it shrinks a car "
        "seen from one side onto the side seen — synthetic partials fed their own true surface, side view: CD-L1 "
        "0.025 with 0.5, 0.003 with 0)")
    colour_weight: float = Field(0.1, ge=0, description="β of paper Eq. 3: weight of the colour Chamfer term (the released code: 0)")
    merge_radius: float = Field(0.01, gt=0, description="canonical units; generated points this close to a measured one are dropped (GenPC: 0.01)")
    sor_k: int = Field(20, ge=2, description="statistical outlier removal of the generated points: neighbours")
    sor_std: float = Field(2.5, gt=0, description="statistical outlier removal: std ratio (GenPC: 2.5)")
    max_generated: int = Field(20000, ge=100, description="cap on generated points (GenPC: FPS to 20 000)")
    confidence_scale: float = Field(0.05, gt=0, description="canonical units; a generated point's confidence halves about every 0.7 × this from the evidence")


class GenPCConfig(_Stage):
    """GenPC (Li, Zhu, Wei, CVPR 2025; liannuaa/GenPC, MIT) as a completer: depth prompting,
    depth-conditioned image synthesis, image-to-3D, fusion. GPU only in practice."""

    device: str = Field("auto", description="'auto' (cuda, else refuse), 'cuda', 'cuda:1', 'cpu' (tiny test models; hours with real ones)")
    dtype: Literal["auto", "float32", "float16", "bfloat16"] = Field("auto", description="'auto': float16 on GPU, float32 on CPU")
    offload: Literal["none", "model", "sequential"] = Field(
        "none", description="diffusers CPU offloading: 'model' (whole models, little slower) or 'sequential' (least GPU memory, slow)")
    download: bool = Field(False, description="fetch weights from the Hub when absent (off: runs never download; `zvec models fetch genpc` does)")
    seed: int = Field(0, description="random seed of both generative models")
    view: GenPCViewConfig = GenPCViewConfig()
    image: GenPCImageConfig = GenPCImageConfig()
    shape: GenPCShapeConfig = GenPCShapeConfig()
    fusion: GenPCFusionConfig = GenPCFusionConfig()


class CompleteConfig(_Stage):
    backend: Literal["prior", "genpc", "none"] = Field("prior", description="completer backend")
    prior: PriorConfig = PriorConfig()
    genpc: GenPCConfig = GenPCConfig()


class PreprocessConfig(_Stage):
    planes: PlaneConfig = PlaneConfig()
    band: BandConfig = BandConfig()
    denoise: DenoiseConfig = DenoiseConfig()


def load_config(model: type[BaseModel], data: dict | None = None, **overrides) -> BaseModel:
    """Build ``model`` from a dict, raising :class:`ConfigError` with a readable message."""
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"settings must be a table of keys, got {type(data).__name__}")
    try:
        return model.model_validate({**(data or {}), **overrides})
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or model.__name__
        if first.get("type") == "extra_forbidden":
            raise ConfigError(f"unknown setting {where} (see `zvec config show` for the "
                              "settings there are)") from None
        raise ConfigError(f"bad setting {where}: {first.get('msg')}") from None


CONFIG_SUFFIXES = (".toml", ".json", ".yaml", ".yml")


def read_config_file(path: str | os.PathLike) -> dict:
    """Settings from a ``.toml``, ``.json`` or ``.yaml``/``.yml`` file, as a dict (errors
    name the file)."""
    path = Path(path)
    if not path.is_file():
        raise FileAccessError("no such config file", path)
    suffix = path.suffix.lower()
    if suffix not in CONFIG_SUFFIXES:
        raise ConfigError(f"{path}: config files are .toml, .json or .yaml")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise FileAccessError(f"cannot read the config file ({exc})", path) from None
    try:
        if suffix == ".toml":
            data = tomllib.loads(text)
        elif suffix == ".json":
            data = json.loads(text)
        else:
            import yaml  # PyYAML, a dependency of Prefect

            data = yaml.safe_load(text)
            data = {} if data is None else data
    except Exception as exc:  # tomllib, json and yaml each raise their own parse errors
        first = first_line(exc)
        raise ConfigError(f"{path}: cannot parse ({first[:200]})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: settings must be a table of keys, got {type(data).__name__}")
    return data


def stage_config(model: type[BaseModel], path: str | os.PathLike | None, section: str) -> BaseModel:
    """``model`` from ``[section]`` of a config file (or the whole file if it has no such
    section); the defaults when ``path`` is None."""
    if path is None:
        return model()
    data = read_config_file(path)
    return load_config(model, data.get(section, data))


class RunConfig(_Stage):
    """The whole run: every stage's settings (hashed into cache keys, written to the manifest)."""

    preprocess: PreprocessConfig = PreprocessConfig()
    segment: SegmentConfig = SegmentConfig()
    filter: FilterConfig = FilterConfig()
    normalize: NormalizeConfig = NormalizeConfig()
    complete: CompleteConfig = CompleteConfig()
    fanout: Literal["in-process", "gpu-pool"] = Field(
        "in-process", description="per-vehicle completion: threads here, or runs of the complete-instance deployment"
    )
    deployment: str = Field("complete-vehicles/zvec-complete-vehicles", description="gpu-pool deployment name")
    gpu_batches: int = Field(
        1, ge=1, description="gpu-pool: child runs per scan, each completing its share of the vehicles "
        "in one process (set to the number of GPUs)")

