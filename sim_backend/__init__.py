"""Robot stand-ins: the kinematic perfect tracker and the MuJoCo backend.

Both implement ``policy_runtime.backend.Backend`` structurally; the shared data types
are in :mod:`sim_backend.types`. Import the backends from their modules
(``sim_backend.kinematic``, ``sim_backend.mujoco_backend``) so that importing the
package does not load MuJoCo.
"""
