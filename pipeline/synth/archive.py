"""Generate the embedded default data set: synthetic sequences written as KITTI and nuScenes archives.

Every sequence drives through a world of its own (train, val and test places differ, as in real splits); the
same world is scanned by a KITTI-like HDL-64E at 10 Hz and by a nuScenes-like HDL-32E at its 2 Hz key frames,
so both readers are exercised on the same streets. Everything is deterministic from ``seed``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation

from pipeline.geometry import invert
from pipeline.synth.drive import simulate_drive
from pipeline.synth.frame import SynthFrame
from pipeline.synth.lidar import lidar_model
from pipeline.synth.world import WorldConfig, build_world
from pipeline.synth.writers import write_kitti_sequence, write_nuscenes


def _kitti_like_tr() -> np.ndarray:
    """A KITTI-like velodyne -> camera-0 extrinsic (calib.txt ``Tr``), exactly rigid.

    The axis permutation of KITTI's rig (camera x = -velodyne y, y = -z, z = x) times a small mounting
    rotation, with KITTI's lever arm, so that the reader's inv(Tr) @ P @ Tr is exercised non-trivially.
    """
    permute = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    mount = Rotation.from_euler("xyz", [0.41, -0.46, 0.02], degrees=True).as_matrix()
    Tr = np.eye(4)
    Tr[:3, :3] = permute @ mount
    Tr[:3, 3] = (-0.012, -0.054, -0.292)
    return Tr


KITTI_TR_VELO_TO_CAM0 = _kitti_like_tr()
KITTI_DIR, NUSCENES_DIR, CONFIG_FILE = "kitti", "nuscenes", "synth.yaml"


class SynthSequence(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = Field(pattern=r"^\d{2}$", description="KITTI sequence number; the nuScenes scene is scene-00NN")
    split: Literal["train", "val", "test"]
    frames: int = Field(ge=2, description="10 Hz frames; the nuScenes scene gets the 2 Hz key frames of that time")


class SynthConfig(BaseModel):
    """What `caesar synth` generates."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    seed: int = 0
    sequences: tuple[SynthSequence, ...] = (
        SynthSequence(name="00", split="train", frames=300),
        SynthSequence(name="06", split="val", frames=150),
        SynthSequence(name="08", split="test", frames=300),
    )
    layouts: tuple[Literal["kitti", "nuscenes"], ...] = ("kitti", "nuscenes")
    kitti_lidar: str = "hdl64e"
    nuscenes_lidar: str = "hdl32e"
    keyframe_hz: float = Field(2.0, gt=0, description="nuScenes key-frame rate")
    world: dict[str, Any] = Field(default_factory=dict, description="WorldConfig overrides")

    def n_scans(self) -> int:
        """Scans that ``synthesize`` writes over all layouts."""
        kitti = sum(s.frames for s in self.sequences) if "kitti" in self.layouts else 0
        nuscenes = sum(_n_keyframes(s.frames, self.keyframe_hz) for s in self.sequences)
        return kitti + (nuscenes if "nuscenes" in self.layouts else 0)


@dataclass(frozen=True)
class SynthReport:
    layout: str
    lidar: str
    scans: int
    seconds: float  # simulation and writing

    @property
    def scans_per_s(self) -> float:
        return self.scans / self.seconds if self.seconds > 0 else float("inf")


def parse_sequences(text: str) -> tuple[SynthSequence, ...]:
    """``"00:train:300,08:test:300"`` -> sequence specs."""
    specs = []
    for item in filter(None, (s.strip() for s in text.split(","))):
        parts = item.split(":")
        if len(parts) != 3:
            raise ValueError(f"sequence spec {item!r} must be NAME:SPLIT:FRAMES, e.g. 08:test:300")
        specs.append(SynthSequence(name=parts[0], split=parts[1], frames=int(parts[2])))
    if not specs:
        raise ValueError("no sequences given")
    return tuple(specs)


def synthesize(out: str | Path, config: SynthConfig, on_scan: Callable[[], None] | None = None) -> list[SynthReport]:
    """Write the archives under ``out/kitti`` and ``out/nuscenes`` and the config to ``out/synth.yaml``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    world_config = WorldConfig(**config.world)
    seeds = [_world_seed(config.seed, k) for k in range(len(config.sequences))]
    worlds = [build_world(world_config, seed) for seed in seeds]
    tick = on_scan or (lambda: None)
    reports = []
    if "kitti" in config.layouts:
        model, start, n = lidar_model(config.kitti_lidar), time.perf_counter(), 0
        T_velo_cam = invert(KITTI_TR_VELO_TO_CAM0)
        for spec, world, seed in zip(config.sequences, worlds, seeds, strict=True):
            frames = simulate_drive(world, model, spec.frames, seed=seed)
            n += write_kitti_sequence(out / KITTI_DIR, spec.name, _counted(frames, tick), T_velo_cam)
        reports.append(SynthReport("kitti", model.name, n, time.perf_counter() - start))
    if "nuscenes" in config.layouts:
        model, start = lidar_model(config.nuscenes_lidar), time.perf_counter()
        # the 2 Hz key frames covering the same drive time as the sequence's 10 Hz frames
        scenes = (
            (
                f"scene-00{spec.name}",
                spec.split,
                _counted(
                    simulate_drive(
                        world,
                        model,
                        _n_keyframes(spec.frames, config.keyframe_hz),
                        seed=seed,
                        rate_hz=config.keyframe_hz,
                    ),
                    tick,
                ),
            )
            for spec, world, seed in zip(config.sequences, worlds, seeds, strict=True)
        )
        n = write_nuscenes(out / NUSCENES_DIR, scenes)
        reports.append(SynthReport("nuscenes", model.name, n, time.perf_counter() - start))
    (out / CONFIG_FILE).write_text(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))
    return reports


def _world_seed(seed: int, sequence_index: int) -> int:
    return seed * 1009 + sequence_index


def _n_keyframes(frames_10hz: int, keyframe_hz: float) -> int:
    return max(2, round((frames_10hz - 1) / 10.0 * keyframe_hz) + 1)


def _counted(frames: Iterator[SynthFrame], tick: Callable[[], None]) -> Iterator[SynthFrame]:
    for frame in frames:
        yield frame
        tick()
