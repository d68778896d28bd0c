"""Minimum-energy reaches per target (issue 15): the arm's dynamics as CasADi expressions
(:mod:`training.oracle.dynamics`), the free-duration optimal-control problem solved with
IPOPT (:mod:`training.oracle.problem`) and the campaign behind ``g1reach oracle``
(:mod:`training.oracle.campaign`)."""
