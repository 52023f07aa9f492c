"""A loop run as a whole: its folder layout (:mod:`.layout`), the round report (:mod:`.report`),
check-run (:mod:`.checks`), a bank's quality against the hidden truth (:mod:`.bank_quality`,
evaluation only) and the streaming driver (:mod:`.stream`)."""
