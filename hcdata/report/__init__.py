"""Curation stage: the dataset report (`hcdata report`) and the exclusion list it writes.
collect (a row per scan from every stage's files), flags (the rules), plots (matplotlib SVG),
thumbs, html (the static page), exclude (renders/exclude.txt), build (the run). Reads the
renders and shards folders; imports the contracts, body (thresholds), render (preview colours)
and shards (split, exclusion list reader). docs/report.md."""
