"""Pictures: BEV PNGs and histograms (:mod:`.bev`), GLB/PLY scenes (:mod:`.mesh`), the `view`
command's scene reader (:mod:`.view`) and the offline HTML page of `review` (:mod:`.review_page`)."""
