"""The real LiDAR samples in tests/data: their root and every file the tests and benchmarks read.

``CAESAR_SHARED_DATA`` points the root at another copy of the same samples.
"""

from __future__ import annotations

import os
from pathlib import Path

SAMPLES = Path(os.environ.get("CAESAR_SHARED_DATA", Path(__file__).resolve().parent / "data"))

# relative to SAMPLES; tests/data/README.md describes them and each folder's SOURCE.md gives source and licence
FILES = (
    "semantickitti_scan/000000.bin",
    "semantickitti_scan/000000.label",
    "single_scans_no_gt/kitti_object/000008.bin",
    "single_scans_no_gt/nuscenes/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin",
    "hdl32e_pair_koide/small_gicp/source.ply",
    "hdl32e_pair_koide/small_gicp/target.ply",
    "hdl32e_pair_koide/small_gicp/T_target_source.txt",
    "hdl32e_pair_koide/fast_gicp/251370668.pcd",
    "hdl32e_pair_koide/fast_gicp/251371071.pcd",
    "av2_7fab2350_two_sweeps/derived_315966265259836000_xyzi_float32.bin",
    "av2_7fab2350_two_sweeps/derived_315966265360032000_xyzi_float32.bin",
    "av2_7fab2350_two_sweeps/derived_T_sweep0_sweep1.txt",
    "av2_7fab2350_two_sweeps/derived_city_SE3_egovehicle_at_sweeps.txt",
    "av2_7fab2350_two_sweeps/city_SE3_egovehicle.feather",
    "av2_7fab2350_two_sweeps/calibration/egovehicle_SE3_sensor.feather",
)


def missing(root: Path = SAMPLES) -> list[str]:
    """The sample files absent under ``root``."""
    return [name for name in FILES if not (root / name).is_file()]
