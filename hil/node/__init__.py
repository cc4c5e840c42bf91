"""The controller node wing: what runs on the controller side of the bus. The node
(:mod:`hil.node.controller_node`, the facade) and its parts: the network
(:mod:`hil.node.network`), one drive per leg (:mod:`hil.node.drive`), the routing of the
cycle's frames to the leg ports (:mod:`hil.node.routing`), the command path
(:mod:`hil.node.commands`) and the supervisor (:mod:`hil.node.supervisor`) with the monitor,
lifecycle and safe stop it decides on; the guarded transmit, and the desired trajectory the
node follows (:mod:`hil.node.trajectory`, :mod:`hil.node.joint_window`). Nothing here imports
:mod:`plant_emulator`."""
