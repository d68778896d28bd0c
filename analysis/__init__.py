"""Trial and campaign reports from MCAP trial archives (paper sec:hardware figures and tables).

* :func:`analysis.mcap_reader.load_trial_archive` reads one archive
  (:mod:`telemetry.archive`) into numpy arrays (:class:`~analysis.mcap_reader.TrialSeries`).
* :func:`analysis.report.trial_report` draws one trial like the paper's fig:hw_trajectory
  (joint excursion, velocities, torques, EE position error with cumulative energy) plus
  its energy breakdown by term and by joint, and writes a JSON summary.
* :func:`analysis.report.campaign_report` aggregates many trials (a directory of archives,
  the service's ``GET /trials`` JSON, or a campaign directory: :mod:`analysis.sources`)
  into tab:hw_results, tab:hw_perjoint with the energy-term shares, fig:hw_ee_error and
  fig:energy_distribution: PNG files (:mod:`analysis.figures`), ``campaign.json`` with
  every number (:mod:`analysis.stats`) and one self-contained ``report.html`` (PNGs
  embedded as base64 data URIs, no external links).
* :func:`analysis.campaign_client.run_campaign` runs the paper's hardware protocol
  (sec:hardware: envelope targets, position-IK residual < 2 cm, batches of targets)
  against a running service over HTTP, resumable, then reports it.
* :func:`analysis.power_data.load_mcap_trials` turns archives with measured power into
  :class:`power.trial_data.TrialData` for ``g1reach power identify --format mcap``.
* :mod:`analysis.fleet` reads the fleet archive in an S3 bucket (issue 28): trials selected
  by robot, date and controller from the index objects, the selected archives fetched with
  their sha256 checked, and :func:`analysis.fleet.fleet_report`: the campaign report of them
  with the robots compared; :mod:`analysis.fleet_power` identifies eq:power from them, all
  together and per robot, with each parameter's spread across the robots.

Figures use matplotlib's object API with the Agg canvas (no pyplot, no global backend
switch, safe in threads). Layer 3: imports ``arm``, ``safety``, ``power`` and
``telemetry``'s archive format; neither FastAPI nor the service nor ``training``.

Statistics: "std" is the population standard deviation (ddof 0), as
``training.evaluation`` reports the simulation tables; percentiles use numpy's linear
interpolation.
"""
