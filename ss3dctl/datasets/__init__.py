"""Dataset readers and generators (KITTI ingest, synthetic scenes)."""
