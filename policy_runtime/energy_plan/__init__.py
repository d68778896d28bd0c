"""The default controller's planner: the minimum-energy reach, planned at admission in
tens of milliseconds (:mod:`.spline`, :mod:`.problem`, :mod:`.planner`). This package's
root holds only its constants, so that settings can read them without SciPy or Pinocchio."""

#: Time from the plan's end to the settle detector's verdict [s]: its 20-tick dwell
#: (``policy_runtime.settle``: 0.2 s) plus the loop's tracking lag at the end of a plan
#: (measured on the nominal MuJoCo plant: ~0.1 s, ``benchmarks/bench_energy_plan.py``).
#: A request's ``max_duration_s`` (to settled) leaves the plan this much less.
SETTLE_ALLOWANCE_S = 0.3
#: The default ``max_duration_s`` of a reach, to settled [s]: chosen from the energy-duration
#: curve of this planner (README, *Energy against time*): on the oracle's 200 targets the
#: mean energy at a 3.3 s plan cap is within 0.5 % of the uncapped optimum, while at 2.3 s
#: it is ~1 % above, at 1.7 s 3 %; the paper's episodes last 3 s (300 steps).
DEFAULT_MAX_DURATION_S = 3.6
