"""Synthetic garage scans and single-vehicle partial scans, with ground truth."""

from ._garage import GarageConfig, GarageScan, make_garage
from ._scanner import BACKGROUND, CLASSES, OUTLIER
from ._vehicles import BODY_TYPES

__all__ = ["BACKGROUND", "BODY_TYPES", "CLASSES", "GarageConfig", "GarageScan", "OUTLIER",
           "make_garage"]

from ._partial import VIEWS, PartialVehicle, make_partial_vehicle  # noqa: E402

__all__ += ["PartialVehicle", "VIEWS", "make_partial_vehicle"]

from ._truth import GroundTruth, load_truth, save_scan, sidecar_paths  # noqa: E402

__all__ += ["GroundTruth", "load_truth", "save_scan", "sidecar_paths"]

# the second generator (shares no shape code with the first or with the completer) and its
# frozen tune / report splits
from ._level import LEVEL_CLASSES, LevelConfig, make_level  # noqa: E402
from .splits import split_scenes  # noqa: E402

__all__ += ["LEVEL_CLASSES", "LevelConfig", "make_level", "split_scenes"]
