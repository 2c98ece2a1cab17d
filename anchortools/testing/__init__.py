"""Factories for tests and benchmarks (not used by the pipeline): synthetic stores and a
codebook (:mod:`.stores`), synthetic anchors and model batches (:mod:`.batches`), logs with
camera frames of known pixels (:mod:`.frame_logs`)."""
