"""The step engine and its storage: atomic Parquet shards, manifests and verification
(:mod:`.shards`), the sharded-step runner (:mod:`.pipeline`), where shards run (:mod:`.executor`),
single-file outputs (:mod:`.outputs`) and progress bars (:mod:`.progress`)."""
