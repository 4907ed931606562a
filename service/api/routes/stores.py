"""``/stores``: the label stores under the store roots, and one committed epoch's statistics (DuckDB)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException
from fastapi import Path as PathParam
from pydantic import BaseModel, ConfigDict

from pipeline import objstore
from service.api.deps import Context
from service.settings import under_bucket_prefix
from service.stores import (
    EpochStats,
    PathNotAllowed,
    StoreNotFound,
    StoreSummary,
    epoch_stats,
    list_stores,
    resolve_under,
    store_name,
)


class StoreList(BaseModel):
    model_config = ConfigDict(extra="forbid")
    stores: list[StoreSummary]


router = APIRouter(prefix="/stores", tags=["stores"])


# OpenAPI link: from the listing to the first store's first epoch's statistics
STATS_LINK = {
    "GetEpochStats": {
        "operationId": "get_epoch_stats",
        "parameters": {"name": "$response.body#/stores/0/name", "epoch": "$response.body#/stores/0/epochs/0"},
    }
}


@router.get("", response_model=StoreList, responses={200: {"description": "the stores", "links": STATS_LINK}})
def get_stores(context: Context) -> StoreList:
    """The label stores (with committed epochs) under the configured store roots."""
    return StoreList(stores=list_stores(context.settings.store_roots))


@router.get(
    "/{name:path}/epochs/{epoch}/stats",
    response_model=EpochStats,
    responses={404: {"description": "no such store or epoch"}},
)
def get_epoch_stats(
    name: Annotated[str, PathParam(min_length=1, max_length=1024, description="store name (GET /stores)")],
    epoch: Annotated[int, PathParam(ge=0, le=100_000)],
    context: Context,
) -> EpochStats:
    """Counts by status and distance bin, quantiles of inlier ratio and AR, failed pairs with their reasons."""
    roots, limit = context.settings.store_roots, context.settings.failed_pairs_limit
    try:
        if objstore.is_remote(name):  # a store in a bucket, named by its URI (s3://bucket/labels/run1)
            if not under_bucket_prefix(name, context.settings.store_buckets):
                raise PathNotAllowed(f"store {name!r} is not under a bucket prefix this service serves")
            return epoch_stats(name, name, epoch, limit)
        path = resolve_under(roots, name, must_exist=True, what="store")
        return epoch_stats(path, store_name(roots, path), epoch, limit)
    except (PathNotAllowed, StoreNotFound) as error:
        raise HTTPException(404, str(error)) from None
