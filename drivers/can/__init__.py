"""CAN driver layer: DBC codec (:mod:`.codec`), bus backends (:mod:`.bus`) and a CAN bus shared
over Zenoh between processes (:mod:`.zenoh_bus`, python-can ``interface="zenoh"``).

Kept import-free on purpose: python-can imports :mod:`drivers.can.zenoh_bus` through its entry
point, and that should not pull in cantools.
"""
