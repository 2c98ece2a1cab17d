"""Factories for tests and benchmarks (not used by the pipeline): synthetic stores and a
codebook (:mod:`.stores`), synthetic ego futures and a sample store of them
(:mod:`.futures`), synthetic anchors and model batches (:mod:`.batches`), camera
frames added to a dataset folder (:mod:`.images`), logs with camera frames of known pixels
(:mod:`.frame_logs`)."""
