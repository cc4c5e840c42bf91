"""Validation campaigns (``hil sweep``): a campaign file's cases as seeded lock-step runs on a Dask
cluster, one results table, a report and plots (README "Validation campaigns").

``campaign`` (the file and its validation), ``cases`` (expansion, ids, seeds), ``engine`` (Dask),
``results`` (the table, resume), ``run`` (the campaign and a single case), ``report`` and
``plots``. The runs themselves are :mod:`hil.runs.case`'s: this wing never names the emulator.
"""
