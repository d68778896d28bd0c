"""The energy oracle's campaign (issue 15): per target, the minimum-energy reach
(:mod:`policy_runtime.oracle`) against the shipped actor and min-jerk, every energy
replayed through the kinematic environment (:mod:`training.oracle.campaign`), and its
figure (:mod:`training.oracle.report`)."""
