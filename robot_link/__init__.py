"""Low-level link to the G1: the unitree_hg message codec (``hg_codec``, over ``cdr``,
``hg_layout``, ``hg_messages``; the battery's ``bms_codec``), a thin Zenoh transport
(``transport``) and the control-loop backend over it (``robot_backend``, with its
settings ``link_config``, errors ``errors`` and command check ``arm_command``). Bottom
of the import graph: ``hw_interface``, numpy, the standard library, crcmod and zenoh
only; ``transport`` (zenoh) is not imported here so that the codec works without it.
"""
