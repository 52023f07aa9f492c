"""Dataset readers and generators (Argoverse 2 ingest, synthetic scenes; KITTI ingest is ss3dctl.kitti.ingest)."""
