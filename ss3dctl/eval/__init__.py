"""Evaluation: KITTI-protocol AP (:mod:`.ap`), its entry points for the CLI and report
(:mod:`.entry`), and the KITTI text formats and camera/LiDAR conversion every KITTI reader uses
(:mod:`ss3dctl.kitti.format`)."""
