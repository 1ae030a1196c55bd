"""Outside checkpoints -> this package (names and layouts only). hf_dinov2: Hugging Face DINOv2."""
