"""The runs wing: what composes a controller with a bus or with the emulator. The run's
configuration (:mod:`hil.runs.run_config`), lock-step over a simulated clock
(:mod:`hil.runs.lockstep`), separate processes (:mod:`hil.runs.processes`), the realtime loop
(:mod:`hil.runs.realtime`, :mod:`hil.runs.realtime_run`), the demo and the comparison, and how a
run ended (:mod:`hil.runs.outcome`). Only this wing (and the command line) may import
:mod:`plant_emulator`."""
