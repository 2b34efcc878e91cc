"""Benchmarks of hltst-twin: side-by-side ratios measured in one run (``twin bench``)."""
