"""The logs wing: recording a run's frames to MCAP (:mod:`hil.logs.record`,
:mod:`hil.logs.record_process`), verifying a log (:mod:`hil.logs.log_verify`), replaying and
exporting it (:mod:`hil.logs.replay`) and the in-memory run log behind the figures
(:mod:`hil.logs.runlog`)."""
