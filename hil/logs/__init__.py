"""The logs wing: recording a run's frames to MCAP (:mod:`hil.logs.record`,
:mod:`hil.logs.record_process`), reading and verifying a log (:mod:`hil.logs.log_read`,
:mod:`hil.logs.log_verify`), replaying it (:mod:`hil.logs.replay`, :mod:`hil.logs.onto_bus`),
exporting and importing python-can's formats (:mod:`hil.logs.log_formats`, MF4 and TRC in
:mod:`hil.logs.mf4_trc`) and the in-memory run log behind the figures (:mod:`hil.logs.runlog`)."""
