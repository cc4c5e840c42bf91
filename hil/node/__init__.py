"""The controller node wing: what runs on the controller side of the bus. The node
(:mod:`hil.node.controller_node`), its monitor, lifecycle, safe stop and guarded transmit, and
the desired trajectory it follows (:mod:`hil.node.trajectory`, :mod:`hil.node.joint_window`).
Nothing here imports :mod:`plant_emulator`."""
