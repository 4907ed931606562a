"""Pseudo-label mining: the CAESAR labeler (DCRM, SATR, RLS) and the baselines that share its code path.

Pure pipeline code: no Ray, no HTTP. ``inputs`` turns scans into what a labeler consumes, a labeler turns a
batch of pairs into ``schemas.labels.PairLabels``, and ``runner`` ties both to an archive for the workers.
"""
