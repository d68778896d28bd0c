"""The reach service: the HTTP face (:mod:`service.api`, a router per resource in
:mod:`service.routers`), the composition root (:mod:`service.composition`) and the trials
with their records (:mod:`service.trials`, :mod:`service.admission_queue`,
:mod:`service.trial_records`, :mod:`service.store`). Telemetry is :mod:`telemetry`, reports
:mod:`analysis`, the ``g1reach`` CLI :mod:`cli`."""
