"""Low-level link to the G1: unitree_hg message codec (``hg_codec``), a thin Zenoh
transport (``transport``) and the control-loop backend over it (``robot_backend``). Bottom of the import graph: numpy, the standard library,
crcmod and zenoh only; ``transport`` (zenoh) is not imported here so that the codec
works without it.
"""
