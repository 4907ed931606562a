"""LiDAR archive readers; importing this package registers "kitti", "nuscenes" and "folder" with open_archive."""

from pipeline.archives import folder, kitti, nuscenes
from pipeline.archives.base import Archive, ArchiveError, open_archive

__all__ = ["Archive", "ArchiveError", "folder", "kitti", "nuscenes", "open_archive"]
