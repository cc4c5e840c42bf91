"""The platform model both sides share: the parameter file (:mod:`hil.platform.params`), the
kinematics (:mod:`hil.platform.kinematics`), the task-space dynamics the controllers design
with and the emulator integrates (:mod:`hil.platform.dynamics`), and their errors
(:mod:`hil.platform.errors`).

Layering: this package imports nothing of :mod:`plant_emulator` and nothing of the controller
side; both the controller (``hil.node``, ``hil.controllers``) and the emulator
(``plant_emulator``) import it (``tests/test_layers.py`` checks it).
"""
