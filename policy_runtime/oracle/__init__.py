"""The minimum-energy reach (issue 15): the arm's dynamics as CasADi expressions
(:mod:`~policy_runtime.oracle.dynamics`), the free-duration optimal-control problem solved
with IPOPT (:mod:`~policy_runtime.oracle.problem`) and the ``optimal`` controller's planner
(:mod:`~policy_runtime.oracle.planner`). CasADi is imported only where these are used: the
admission worker at the first optimal reach, ``g1reach oracle`` and evaluation; never on
the control thread, which samples the plan (:mod:`policy_runtime.trajectory`)."""
