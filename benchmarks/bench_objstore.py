"""Archives and label stores in a bucket against local paths, side by side in one run.

The bucket server is moto's S3 server on 127.0.0.1 (the one the tests use), reached over HTTP through
``AWS_ENDPOINT_URL`` exactly as S3 would be; it keeps objects in memory, so the figures measure the client
path (s3fs, retries, request overheads), not a network or a disk.

1. The same labeling job (``bench_workers``' "nn" job, 2 labeler actors on a local Ray) with archive and store
   on local paths, then both in the bucket: pairs/s over the job's wall time, and the ratio.
2. Store write and read MB/s: ``--shards`` shards of ``--shard-pairs`` pairs with ``--shard-labels`` labels
   each, written with ``write_shard`` (Parquet + commit record) and read back with ``read_unit``.
3. DuckDB statistics over a store of ``--rows`` pairs (``bench_workers``' synthetic store and queries) on local
   disk and in the bucket (an Arrow dataset there: DuckDB's httpfs is not used): median of 3 per query.

    .venv/bin/python benchmarks/bench_objstore.py [--pairs 12] [--rows 100000]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

# benchmarks/ is on sys.path when a script runs from there
from bench_workers import QUERIES, _Row, archive_root, labeling_job, print_table, synthetic_store
from results import ResultFile, add_json_argument

from schemas.label_store import rows_to_table
from schemas.labels import PairLabels
from schemas.scan import ScanPair
from workers.store import LabelStore, open_store

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for the tests' S3 server
from tests import s3_server


def shard_table(pairs: int, labels: int) -> pa.Table:
    """``pairs`` ok rows with ``labels`` random labels and SPD targets each (about a labeled shard's size)."""
    rng = np.random.default_rng(1)
    rows = []
    for k in range(pairs):
        result = PairLabels(
            status="ok",
            source_index=rng.integers(0, 120_000, labels).astype(np.int32),
            target_index=rng.integers(0, 120_000, labels).astype(np.int32),
            weights=rng.random(labels).astype(np.float32),
            T_target_source=np.eye(4),
            spd_source_index=rng.integers(0, 120_000, labels // 4).astype(np.int32),
            spd_target_index=rng.integers(0, 120_000, labels // 4).astype(np.int32),
            spd_weights=rng.random(labels // 4).astype(np.float32),
            timings=(("select", 0.1),),
        )
        rows.append(_Row(ScanPair("00", k, k + 1, None, 12.0), result))
    return rows_to_table(rows, "t-io", 0, [0.5] * pairs)


def store_io(uri: str, table: pa.Table, shards: int) -> tuple[float, float, float]:
    """(MB written, write MB/s, read MB/s) of ``shards`` copies of ``table`` through the store."""
    store = open_store(uri, create=True)
    store.claim_epoch(0, "t-io", "io", "bench")
    start = time.perf_counter()
    for shard in range(shards):
        store.write_shard(table, 0, "t-io", shard, 0, "bench")
    write_s = time.perf_counter() - start
    manifest = store.write_manifest(0, shards_planned=shards)
    epoch = store.epoch(0)
    start = time.perf_counter()
    for unit in epoch.units():
        epoch.read_unit(unit)
    read_s = time.perf_counter() - start
    mb = manifest.bytes / 1e6
    return mb, mb / write_s, mb / read_s


def query_times(store: LabelStore) -> dict[str, float]:
    """Milliseconds per query (median of 3), and connect + first query."""
    start = time.perf_counter()
    con = store.connect()
    con.execute(QUERIES["count by status"]).fetchall()
    out = {"connect + first query": 1000 * (time.perf_counter() - start)}
    for name, sql in QUERIES.items():
        times = []
        for _ in range(3):
            start = time.perf_counter()
            con.execute(sql).fetchall()
            times.append(time.perf_counter() - start)
        out[name] = 1000 * statistics.median(times)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=12)
    parser.add_argument("--cpus", type=int, default=2)
    parser.add_argument("--shards", type=int, default=20)
    parser.add_argument("--shard-pairs", type=int, default=16)
    parser.add_argument("--shard-labels", type=int, default=5000)
    parser.add_argument("--rows", type=int, default=100_000)
    parser.add_argument("--labels", type=int, default=16, help="labels per pair of the DuckDB store")
    add_json_argument(parser, "bench_objstore")
    args = parser.parse_args()
    result = ResultFile.start("bench_objstore", vars(args))

    from workers.cluster import connect, shutdown

    s3_server.configure_environment()  # before Ray starts, so that its workers reach the same server
    table: list[tuple[str, str]] = [("load average (1 min) at start", f"{os.getloadavg()[0]:.1f}")]
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        server = s3_server.start_moto(int(os.environ[s3_server.PORT_ENV]), tmp / "moto.log")
        try:
            bucket = s3_server.new_bucket("bench")
            local_root = archive_root(tmp / "archive")
            start = time.perf_counter()
            bucket_root = s3_server.upload_tree(local_root, bucket, "lidar/kitti")
            table.append(("archive upload to the bucket, s", f"{time.perf_counter() - start:.1f}"))

            connect("local", num_cpus=args.cpus, object_store_memory=300 * 1024 * 1024)
            try:
                rates = {}
                for where, root, store in (
                    ("local paths", str(local_root), str(tmp / "store")),
                    ("bucket", bucket_root, f"s3://{bucket}/labels/job"),
                ):
                    _, report = labeling_job(root, store, args.pairs, workers=2)  # type: ignore[arg-type]
                    rates[where] = args.pairs / report.wall_seconds
                    table.append((f"labeling, archive + store on {where}: pairs/s (job wall)", f"{rates[where]:.3f}"))
            finally:
                shutdown()
            table.append(("labeling: bucket / local paths", f"{rates['bucket'] / rates['local paths']:.2f}x"))

            shard = shard_table(args.shard_pairs, args.shard_labels)
            for where, uri in (("local", str(tmp / "io")), ("bucket", f"s3://{bucket}/labels/io")):
                mb, write_mbs, read_mbs = store_io(uri, shard, args.shards)
                table.append((f"store {where}: {args.shards} shards, MB", f"{mb:.1f}"))
                table.append((f"store {where}: write MB/s / read MB/s", f"{write_mbs:.1f} / {read_mbs:.1f}"))

            for where, uri in (("local", str(tmp / "big")), ("bucket", f"s3://{bucket}/labels/big")):
                start = time.perf_counter()
                big = synthetic_store(uri, args.rows, args.labels)  # type: ignore[arg-type]
                table.append((f"{args.rows}-pair store {where}: written in s", f"{time.perf_counter() - start:.1f}"))
                for name, ms in query_times(big).items():
                    table.append((f"DuckDB {where}: {name}, ms", f"{ms:.1f}"))
        finally:
            s3_server.stop(server)

    table.append(("load average (1 min) at end", f"{os.getloadavg()[0]:.1f}"))
    print_table(table)
    result.write({"figures": [{"what": what, "value": value} for what, value in table[1:-1]]}, args.json)


if __name__ == "__main__":
    main()
