"""Ray side of the labeling service (shard planning, labeler actors, commits); built by the service issue."""
