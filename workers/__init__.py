"""Ray side of the labeling service.

``cluster`` connects to Ray (a private local one, or an existing cluster), ``shards`` plans a job's pairs into
shards with stable ids, ``actors`` is the labeler actor (teacher, segmenter and labeler loaded once),
``store`` + ``commit`` are the label store (Parquet shards, create-if-absent commit records, epoch manifests,
DuckDB views) and ``driver`` runs a job: bounded in-flight work, retries with backoff, resume, publication.
"""
