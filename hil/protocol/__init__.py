"""The CAN wire protocol, defined by ``dbc/stewart_hil.dbc``.

* :mod:`hil.protocol.codec` -- :class:`~hil.protocol.codec.Protocol` (typed encoders) and
  :class:`~hil.protocol.codec.Decoder` (checks: id, length, format, CRC, counter, range);
* :mod:`hil.protocol.e2e` -- CRC-8 SAE J1850 with data id, alive counter rules;
* :mod:`hil.protocol.layout`, :mod:`hil.protocol.fastpath` -- bit layouts from the DBC and the
  generated pack/unpack functions;
* :mod:`hil.protocol.profiles`, :mod:`hil.protocol.schedule`, :mod:`hil.protocol.busload` --
  bus profiles, what is sent per cycle, worst-case bus load and :func:`check_budget`.
"""
