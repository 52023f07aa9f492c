"""Programs on the far side of the external-detector contract (:mod:`ss3dctl.detector.external`).

They are what ``TRAIN_CMD`` and ``PREDICT_CMD`` run: each reads the KITTI root it is given and
writes a checkpoint folder or KITTI result files, and knows nothing of the run folder.

- :mod:`ss3dctl.adapters.builtin`: ss3dctl's own pillar detector behind the contract (the example,
  and what the tests run the external path with).
- :mod:`ss3dctl.adapters.openpcdet`: OpenPCDet (``create_kitti_infos``, ``tools/train.py``,
  ``tools/test.py --save_to_file``); standard library only, so it runs in OpenPCDet's environment.
"""
