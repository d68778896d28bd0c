"""Robot stand-ins: the kinematic perfect tracker, the MuJoCo backend and the MuJoCo
robot emulator speaking the robot's wire protocol (``robot_emulator``, its settings
``emulator_config``, ``g1reach sim``: ``emulator_cli``).

Both implement ``hw_interface.Backend`` structurally; the shared data types
are in :mod:`hw_interface`. Import the backends from their modules
(``sim_backend.kinematic``, ``sim_backend.mujoco_backend``) so that importing the
package does not load MuJoCo.
"""
