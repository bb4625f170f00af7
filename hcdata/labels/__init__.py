"""Labels on the scan surface: fusion of labelled views into all views, consistency, scores
(docs/labels.md). Modules: surface (lift / vote / fill / render back, propagate_mask), fuse,
consistency, score, labelsets (label sets of a scan by name)."""
