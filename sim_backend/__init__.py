"""Robot stand-ins: the kinematic perfect tracker and the MuJoCo backend."""
