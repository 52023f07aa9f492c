"""The mining parts of SS3D++ (Algorithm 2 and what surrounds it): the density curriculum
(:mod:`.curriculum`), the clutter and weak-teacher guards (:mod:`.guards`), the bank's self-correction
(:mod:`.revision`), pairing a candidate with its augmented twin (:mod:`.twins`) and GT-sampling from
the bank (:mod:`.gt_sampling`). The steps that use them live in :mod:`ss3dctl.steps`."""
