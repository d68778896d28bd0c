"""Report and campaign constants: tolerances, statistics, figure settings, HTTP timeouts and file names."""

from __future__ import annotations

import math


# ------------------------------------------------------------------------- constants
#: Success tolerance on the final position error [m] (paper sec:hardware and eq:r_success: 4 cm).
POSITION_TOLERANCE_M = 0.04
#: Success tolerance on the final orientation error [rad] (paper: 0.15 rad = 8.6 deg).
ORIENTATION_TOLERANCE_RAD = 0.15
#: Energy percentiles of fig:energy_distribution [%].
ENERGY_PERCENTILES = (5, 10, 25, 50, 75, 90, 95)
#: Degrees of freedom of the reported std (0: population std, as training.evaluation.summary_stats).
STD_DDOF = 0
#: Unit conversions: centimetres per metre, degrees per radian.
CM_PER_M = 100.0
DEG_PER_RAD = 180.0 / math.pi
#: PNG resolution [dots per inch] (a 10 in wide figure -> 1200 px).
FIGURE_DPI = 120
#: Seed of the horizontal jitter of the points over the box plot (deterministic figures).
JITTER_SEED = 0
#: Short joint labels of the paper's tables (tab:hw_perjoint), arm.JOINT_NAMES order.
JOINT_LABELS = ("Sh. pitch", "Sh. roll", "Sh. yaw", "Elbow", "Wr. roll", "Wr. pitch", "Wr. yaw")
#: Trial states with an outcome (service.store.TERMINAL minus ``rejected``: no motion).
OUTCOME_STATUSES = ("succeeded", "failed", "aborted", "interrupted")
#: Trial states after which a trial never changes: the outcomes and ``rejected`` (the
#: service's ``service.store.TERMINAL``, the HTTP API's contract; a test holds them equal).
TERMINAL_STATUSES = OUTCOME_STATUSES + ("rejected",)
#: MCAP magic, first and last 8 bytes of a finished file (MCAP spec, "Magic").
MCAP_MAGIC = b"\x89MCAP0\r\n"

#: run_campaign: most position-IK draws per target before giving up [draws] (the default
#: box is ~37 % reachable, safety.envelope, so 200 draws fail with probability ~1e-40).
CAMPAIGN_MAX_DRAWS_PER_TARGET = 200
#: run_campaign: IK random restarts per draw (paper sec:workspace: 30).
CAMPAIGN_IK_RESTARTS = 30
#: run_campaign: targets the service rejects at admission are redrawn at most this often [attempts].
CAMPAIGN_MAX_ADMISSION_ATTEMPTS = 5
#: run_campaign: HTTP timeouts [s]: connect, and read (a ?wait=true reach holds up to the
#: trial timeout, <= 30 s by service.schemas.ReachBody, plus the service's 30 s margin).
HTTP_CONNECT_TIMEOUT_S = 10.0
HTTP_READ_TIMEOUT_S = 90.0
#: run_campaign: how long to poll a trial that ?wait=true returned unfinished [s].
TRIAL_POLL_TIMEOUT_S = 120.0
TRIAL_POLL_PERIOD_S = 0.1
#: run_campaign: the archive is finished by the service's telemetry thread shortly after
#: the trial record turns terminal; an unfinished download is retried this often, this far apart.
ARCHIVE_DOWNLOAD_ATTEMPTS = 50
ARCHIVE_RETRY_DELAY_S = 0.2
#: run_campaign: a full queue (HTTP 429, another client) is retried this often, this far apart.
QUEUE_FULL_ATTEMPTS = 60
QUEUE_FULL_DELAY_S = 1.0
#: run_campaign file names inside out_dir.
CAMPAIGN_TRIALS_FILE = "campaign_trials.jsonl"
CAMPAIGN_CONFIG_FILE = "campaign_config.json"
CAMPAIGN_FORMAT = "g1reach.campaign/1"
#: Upper percentile of the energy per reach in the robot comparison of a fleet report [%]
#: (issue 28: "mean, median, p95").
ROBOT_ENERGY_PERCENTILE = 95
