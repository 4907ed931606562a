"""A submitted job spec checked against the service's roots and archives; refusals are 422s naming the field."""

from __future__ import annotations

import logging
from pathlib import Path

from fastapi import Request
from fastapi.responses import JSONResponse

from pipeline import objstore
from schemas.jobs import JobSpec
from service.settings import Settings, under_bucket_prefix
from service.stores import PathNotAllowed, public_message, resolve_under

log = logging.getLogger(__name__)


class SpecError(ValueError):
    """A job spec the service refuses; ``field`` is its dotted location in the body."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field, self.message = field, message


def validate_spec(spec: JobSpec, settings: Settings) -> JobSpec:
    """The spec with every path resolved under its roots, or SpecError naming the first bad field."""
    if spec.shard_size > settings.max_shard_size:
        raise SpecError("shard_size", f"shard_size {spec.shard_size} exceeds the service's {settings.max_shard_size}")
    _check_labeler(spec)
    archive_root: Path | str
    if objstore.is_remote(spec.archive_root):
        archive_root = _bucket_uri(settings.data_buckets, spec.archive_root, "archive_root")
    else:
        archive_root = _resolve(settings.data_roots, spec.archive_root, "archive_root", must_exist=True)
        if not archive_root.is_dir():
            raise SpecError("archive_root", f"archive_root {spec.archive_root!r} is not a folder")
    spec = _check_poses(spec, settings)
    _check_archive(spec, archive_root)
    model_roots = settings.data_roots + settings.store_roots
    teacher = spec.teacher
    if teacher.checkpoint is not None:
        checkpoint = _resolve(model_roots, teacher.checkpoint, "teacher.checkpoint", must_exist=True)
        teacher = teacher.model_copy(update={"checkpoint": str(checkpoint)})
    segmenter = spec.segmenter
    if segmenter is not None and segmenter.checkpoint is not None:
        checkpoint = _resolve(model_roots, segmenter.checkpoint, "segmenter.checkpoint", must_exist=True)
        segmenter = segmenter.model_copy(update={"checkpoint": str(checkpoint)})
    store = _store_location(settings, spec.store, "store")
    cache = None if spec.cache is None else str(_store_location(settings, spec.cache, "cache"))  # beside the stores
    return spec.model_copy(
        update={
            "archive_root": str(archive_root),
            "store": str(store),
            "cache": cache,
            "teacher": teacher,
            "segmenter": segmenter,
        }
    )


def _store_location(settings: Settings, value: str, field: str) -> Path | str:
    """A folder (or bucket prefix) under the store roots for a label store or a scan cache."""
    if objstore.is_remote(value):
        uri = _bucket_uri(settings.store_buckets, value, field)
        if uri in settings.store_buckets:
            raise SpecError(field, f"{field} {value!r} is a store prefix itself; name a prefix under it")
        return uri
    path = _resolve(settings.store_roots, value, field, must_exist=False)
    if path in settings.store_roots:
        raise SpecError(field, f"{field} {value!r} is a store root itself; name a folder under it")
    if path.exists() and not path.is_dir():
        raise SpecError(field, f"{field} {value!r} exists and is not a folder")
    return path


def _resolve(roots: tuple[Path, ...], value: str, field: str, *, must_exist: bool) -> Path:
    try:
        return resolve_under(roots, value, must_exist=must_exist, what=field)
    except PathNotAllowed as error:
        raise SpecError(field, str(error)) from None


def _bucket_uri(prefixes: tuple[str, ...], value: str, field: str) -> str:
    """A bucket URI allowed by the settings' prefixes (on whole path segments), without a trailing slash."""
    if not under_bucket_prefix(value, prefixes):
        log.info("refused %s %r: not under the bucket prefixes %s", field, value, list(prefixes))
        raise SpecError(field, f"{field} {value!r} is not under a bucket prefix this service serves")
    return value.rstrip("/")


def _check_labeler(spec: JobSpec) -> None:
    from pipeline.labeler.base import LABELERS, LabelerOptionsError, labeler_config

    try:
        labeler_config(spec.labeler, spec.labeler_options)
    except LabelerOptionsError as error:
        raise SpecError("labeler" if spec.labeler not in LABELERS else "labeler_options", str(error)) from None


def _check_poses(spec: JobSpec, settings: Settings) -> JobSpec:
    """A folder archive's pose file: an absolute one under the data roots, a relative one inside its folder."""
    poses = spec.archive_options.poses
    if poses is None:
        return spec
    if objstore.is_remote(poses):
        _bucket_uri(settings.data_buckets, poses, "archive_options.poses")
        return spec
    if Path(poses).is_absolute():
        path = _resolve(settings.data_roots, poses, "archive_options.poses", must_exist=True)
        options = spec.archive_options.model_copy(update={"poses": str(path)})
        return spec.model_copy(update={"archive_options": options})
    if ".." in Path(poses).parts:
        raise SpecError("archive_options.poses", f"archive_options.poses {poses!r} leaves the sequence folder")
    return spec


def _check_archive(spec: JobSpec, root: Path | str) -> None:
    from pipeline.archives import ArchiveError, open_archive
    from pipeline.pairs import PairSelectionError, check_listed_pairs
    from schemas.scan import ScanPair
    from workers.shards import select_pairs

    try:
        archive = open_archive(spec.dataset, root, **spec.archive_options.given())
        if spec.pairs.listed:
            listed = [ScanPair(p.sequence, p.source, p.target) for p in spec.pairs.listed]
            try:
                check_listed_pairs(archive, listed, "pairs.listed")
            except PairSelectionError as error:
                raise SpecError("pairs.listed", str(error)) from None
        elif spec.pairs.sequences:
            known = set(archive.sequences(None))
            missing = [s for s in spec.pairs.sequences if s not in known]
            if missing:
                raise SpecError("pairs.sequences", f"unknown sequences {missing}; the archive has {sorted(known)}")
        elif not archive.sequences(spec.pairs.split):
            raise SpecError("pairs.split", f"the archive has no sequences of split {spec.pairs.split!r}")
        if not spec.pairs.listed:  # a selection that plans no pair is the request's fault, not a failed job
            try:
                select_pairs(spec, archive)
            except PairSelectionError as error:
                raise SpecError("pairs", public_message(str(error), root, spec.archive_root)) from None
        if spec.dataset == "folder":  # read the pose files now: a bad one is the request's fault
            field = "archive_options.poses" if spec.archive_options.poses else "archive_root"
            try:
                for sequence in archive.sequences():
                    archive.index(sequence)
            except ArchiveError as error:
                raise SpecError(field, f"{field}: {error}") from None
    except (ArchiveError, OSError, objstore.ObjectStoreUnavailableError) as error:
        log.info("archive_root %r (%s) cannot be opened: %s", spec.archive_root, root, error)
        reason = public_message(str(error), root, spec.archive_root)
        raise SpecError("archive_root", f"cannot open {spec.dataset} archive {spec.archive_root!r}: {reason}") from None
    except ValueError as error:  # an unknown split name
        if isinstance(error, SpecError):
            raise
        raise SpecError("pairs.split", public_message(str(error), root, spec.archive_root)) from None


def spec_error_response(_: Request, error: Exception) -> JSONResponse:
    assert isinstance(error, SpecError)
    loc = ["body", *error.field.split(".")]
    return JSONResponse(
        status_code=422, content={"detail": [{"loc": loc, "msg": error.message, "type": "value_error"}]}
    )
