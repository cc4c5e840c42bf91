"""The bus wing: opening a python-can bus from configuration (:mod:`hil.bus.opener`), the arming
interlock that keeps a run off real drives unless armed (:mod:`hil.bus.arming`), the socket-pair
bus between two processes of one machine (:mod:`hil.bus.pair_bus`) and the kernel's SYNC through
SocketCAN's broadcast manager (:mod:`hil.bus.kernel_sync`)."""
