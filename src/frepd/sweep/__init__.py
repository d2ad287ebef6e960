"""Parameter sweeps on Ray (``frepd sweep``): sweep files (:mod:`.spec`), their variants run as
Ray tasks (:mod:`.runner`), the results table (:mod:`.results`) and its plots (:mod:`.report`)."""
