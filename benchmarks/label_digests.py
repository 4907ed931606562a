"""Digests of the labels the labelers produce, to check that a change to the labelers keeps them bit for bit.

A development tool, not a benchmark: it prints and writes (``--out``) one SHA-256 per labeled setting over every
deterministic field of the labels (raw-point indices, weights, poses, scores, SPD targets, AR, EM iterations,
confidences; not the timings), and with ``--check FILE`` compares them against an earlier run and exits 1 on a
difference. Settings, at sizes that run every labeler and ablation path in a few minutes on two cores:

- every row of ``benchmarks/bench_labeler.py`` (Table 3's ablations, the rows beyond the paper, the cost rows and
  the baselines) on ``--pairs`` pairs of a generated HDL-64E archive at I <= 5, in batches of 2;
- the hard settings: CAESAR and the EYOC-style baseline at I <= 30 and on the HDL-32E nuScenes layout at I <= 2;
- CAESAR on a batch of 8 pairs, and DCRM's reselection of the labeler benchmark's pick shares;
- the real SemanticKITTI scan against a moved copy of it (yaw 10 deg, 2 m), F_sem from a seeded random UNet;
- ``caesar label-pair``'s output (without its seconds column) on the real HDL-32E and Argoverse 2 pairs.

The teacher is the small seeded random init; F_sem is the oracle on the synthetic scans. ``label_digests.json``
beside this script holds the digests of the labels as the labelers give them now, less CAESAR on the nuScenes
pairs, whose labels vary from run to run (so its digest is reported, never compared).

    .venv/bin/python benchmarks/label_digests.py [--out digests.json] [--check benchmarks/label_digests.json]
        [--only "I<=5 CAESAR,label-pair"]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench_labeler beside this script
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for the real samples
from tests.samples import SAMPLES

THREADS = 2


def labels_digest(rows: list[Any]) -> str:
    """SHA-256 over every deterministic field of each PairLabels (``rows``: LabeledPair or PairLabels)."""
    digest = hashlib.sha256()
    for row in rows:
        labels = getattr(row, "labels", row)
        for name, value in sorted(vars(labels).items()):
            if name == "timings":
                continue
            digest.update(name.encode())
            if isinstance(value, np.ndarray):
                digest.update(f"{value.dtype}{value.shape}".encode() + np.ascontiguousarray(value).tobytes())
            else:
                digest.update(repr(value).encode())
    return digest.hexdigest()


def synthetic_root(tmp: Path, layout: str, frames: int) -> Path:
    from pipeline.synth.archive import SynthConfig, SynthSequence, synthesize

    sequence = SynthSequence(name="00", split="train", frames=frames)
    synthesize(tmp / layout, SynthConfig(seed=3, layouts=(layout,), sequences=(sequence,)))
    return tmp / layout / layout


def label_setting(common: dict[str, Any], labeler: str, options: dict[str, Any], batch: int) -> str:
    """The digest of the rows the labeler benchmark's label_row would label in this setting."""
    from bench_labeler import bench_pairs, make_cache

    from pipeline.labeler.base import make_labeler
    from pipeline.labeler.runner import PairLabelingRunner, build_teacher

    archive, pairs = bench_pairs(common)
    teacher = build_teacher(None, small=True)
    the_labeler = make_labeler(labeler, options)
    cache = make_cache(common["cache"], None, teacher.config.voxel_size) if the_labeler.needs_semantics else None
    runner = PairLabelingRunner(teacher, the_labeler, cache.segmenter if cache else None, cache=cache)
    rows = [row for first in range(0, len(pairs), batch) for row in runner.label(archive, pairs[first : first + batch])]
    return labels_digest(rows)


def reselection_digest(common: dict[str, Any]) -> str:
    """DCRM's reselection (rows, candidates) on the teacher's features, as the pick shares read it."""
    from bench_labeler import bench_pairs, make_cache

    from pipeline.labeler.caesar import CaesarConfig, CaesarLabeler
    from pipeline.labeler.dcrm import pair_cues, reselect
    from pipeline.labeler.inputs import PairInput, prepare_cloud
    from pipeline.labeler.runner import build_teacher

    archive, pairs = bench_pairs(common)
    teacher = build_teacher(None, small=True)
    cache = make_cache(common["cache"], None, teacher.config.voxel_size)
    digest = hashlib.sha256()
    for overrides in ({}, {"dcrm": {"feature_weight": 100.0}}, {"use_dcrm": False}):
        config = CaesarLabeler(CaesarConfig.model_validate(overrides)).dcrm_config
        for pair in pairs:
            scans = [archive.load(pair.sequence, frame) for frame in (pair.source, pair.target)]
            source, target = (prepare_cloud(scan.points, teacher, None, cues=cache.cues(scan)) for scan in scans)
            matches = reselect(source.features, target.features, pair_cues(PairInput(source, target), config), config)
            for tensor in (matches.src_rows, matches.tgt_rows, matches.candidates, matches.scores):
                digest.update(tensor.contiguous().numpy().tobytes())
    return digest.hexdigest()


def unet_checkpoint(tmp: Path) -> str:
    """A seeded random init of the built-in UNet (F_sem of the real scans), saved once into ``tmp``."""
    from pipeline.segmentation.unet import SegUNet, UNetConfig, save_unet_checkpoint

    checkpoint = tmp / "unet-random.pt"
    if not checkpoint.exists():
        torch.manual_seed(0)
        save_unet_checkpoint(str(checkpoint), SegUNet(UNetConfig()).eval())
    return str(checkpoint)


def real_scan_digest(tmp: Path) -> str:
    """CAESAR's labels of the real SemanticKITTI scan against its moved copy (as benchmarks/bench_scan_cache.py)."""
    from bench_scan_cache import labels_of, moved, scan_of, yaw_pose

    from pipeline.scan_cache import ScanCache, segmenter_hash
    from pipeline.segmentation.base import make_segmenter

    checkpoint = unet_checkpoint(tmp)
    cache = ScanCache(tmp / "real-cache", make_segmenter("unet", checkpoint), segmenter_hash("unet", checkpoint), 0.3)
    raw = np.fromfile(SAMPLES / "semantickitti_scan" / "000000.bin", dtype=np.float32).reshape(-1, 4)
    source = scan_of(np.ascontiguousarray(raw[:, :3]), np.ascontiguousarray(raw[:, 3]), "real/000000")
    return labels_digest([labels_of(cache, source, moved(source, yaw_pose(10.0, 2.0)))])


def label_pair_digests(tmp: Path) -> dict[str, str]:
    """``caesar label-pair`` on the real pairs as folder archives, each labeler; its output without the seconds."""
    from typer.testing import CliRunner

    from service.cli import app

    koide, av2 = tmp / "koide", tmp / "av2"
    koide.mkdir()
    av2.mkdir()
    shutil.copy(SAMPLES / "hdl32e_pair_koide/small_gicp/source.ply", koide / "0_source.ply")
    shutil.copy(SAMPLES / "hdl32e_pair_koide/small_gicp/target.ply", koide / "1_target.ply")
    for index, sweep in enumerate(("315966265259836000", "315966265360032000")):
        shutil.copy(SAMPLES / f"av2_7fab2350_two_sweeps/derived_{sweep}_xyzi_float32.bin", av2 / f"{index}.bin")
    checkpoint = unet_checkpoint(tmp)
    digests = {}
    for folder in (koide, av2):
        for labeler in ("caesar", "eyoc", "nn"):
            result = CliRunner().invoke(app, ["label-pair", f"{folder.name}/0", f"{folder.name}/1", "--root",
                                              str(folder), "--dataset", "folder", "--labeler", labeler,
                                              "--segmenter-checkpoint", checkpoint])  # fmt: skip
            lines = result.output.splitlines()
            # the stage table's seconds are timings: keep its stage names only
            kept = [
                line.split()[0] if len(line.split()) == 2 and _is_number(line.split()[1]) else line for line in lines
            ]
            digests[f"label-pair {folder.name} {labeler} (exit {result.exit_code})"] = hashlib.sha256(
                "\n".join(kept).encode()
            ).hexdigest()
    return digests


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=2, help="pairs per setting")
    parser.add_argument("--out", default=None, help="write the digests to this JSON file")
    parser.add_argument("--check", default=None, help="compare against this JSON file; exit 1 on a difference")
    parser.add_argument("--only", default=None, help="comma-separated setting-name prefixes (default: all)")
    args = parser.parse_args()
    torch.set_num_threads(THREADS)
    from bench_labeler import rows

    def wanted(name: str) -> bool:
        return args.only is None or any(name.startswith(prefix) for prefix in args.only.split(","))

    digests: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as folder:
        tmp = Path(folder)
        frames = {"kitti": 40, "nuscenes": 60}
        roots: dict[str, str] = {}

        def common(layout: str, **overrides: Any) -> dict[str, Any]:
            """The settings of an archive of ``layout``, generated on first use (only what the wanted settings read)."""
            if layout not in roots:
                roots[layout] = str(synthetic_root(tmp, layout, frames[layout]))
            base = {"root": roots[layout], "layout": layout, "pairs": args.pairs, "i_max": 5}
            return base | {"cache": str(tmp / "cache")} | overrides

        settings: dict[str, tuple[str, dict[str, Any], str, dict[str, Any], int]] = {
            f"I<=5 {name}": ("kitti", {}, labeler, options, 2) for name, (labeler, options) in rows().items()
        }
        for name in ("CAESAR", "EYOC-style"):
            labeler, options = rows()[name]
            settings[f"I<=30 {name}"] = ("kitti", {"i_max": 30}, labeler, options, 2)
            settings[f"nuScenes I<=2 {name}"] = ("nuscenes", {"i_max": 2}, labeler, options, 2)
        settings["batch of 8 CAESAR"] = ("kitti", {"pairs": 8}, "caesar", {}, 8)
        for name, (layout, overrides, labeler, options, batch) in settings.items():
            if wanted(name):
                digests[name] = label_setting(common(layout, **overrides), labeler, options, batch)
                print(f"{name:<40} {digests[name]}", flush=True)
        if wanted("DCRM reselection"):
            digests["DCRM reselection"] = reselection_digest(common("kitti"))
        if wanted("real SemanticKITTI"):
            digests["real SemanticKITTI vs moved copy"] = real_scan_digest(tmp)
        if wanted("label-pair"):
            digests |= label_pair_digests(tmp)
    for name, value in digests.items():
        print(f"{name:<40} {value}")
    if args.out:
        Path(args.out).write_text(json.dumps(digests, indent=1) + "\n")
    if args.check:
        before = json.loads(Path(args.check).read_text())
        differ = [name for name in digests if name in before and before[name] != digests[name]]
        missing = [name for name in before if name not in digests and wanted(name)]
        for name in differ:
            print(f"DIFFERS: {name}")
        for name in missing:
            print(f"MISSING: {name}")
        for name in (name for name in digests if name not in before):
            print(f"NEW (not in {args.check}): {name}")
        checked = len([name for name in digests if name in before])
        print(f"{checked - len(differ)} of {checked} digests identical to {args.check}")
        if differ or missing:
            sys.exit(1)


if __name__ == "__main__":
    main()
