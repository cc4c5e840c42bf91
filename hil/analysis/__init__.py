"""The analysis wing: the paper's Table 2 metrics (:mod:`hil.analysis.metrics`) and the figures
(:mod:`hil.analysis.plots`)."""
