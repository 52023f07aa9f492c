"""Everything KITTI: the text formats and camera/LiDAR conversion every KITTI reader uses
(:mod:`.format`), the label fields export writes (:mod:`.fields`), ingest of a KITTI object root
(:mod:`.ingest`) and the door to external detectors, export and import of predictions
(:mod:`.interop`)."""
