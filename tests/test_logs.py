"""Structured logs: JSON lines through a queue, with the trial id and values."""

import io
import json
import logging
import time

import numpy as np

from service.logs import configure_logging


def test_json_lines_carry_the_structured_values():
    stream = io.StringIO()
    listener = configure_logging("INFO", stream)
    try:
        log = logging.getLogger("g1reach.trials")
        log.error("fault_latched", extra={"trial_id": "abc123", "reason": "joint_velocity",
                                          "details": {"value_rad_s": np.float64(13.2), "limit_rad_s": 12.0,
                                                      "q_rad": np.zeros(2), "bad": float("nan")}})
        logging.getLogger("g1reach.trials").debug("not at info level")
        t_end = time.monotonic() + 5
        while not stream.getvalue() and time.monotonic() < t_end:
            time.sleep(0.01)
    finally:
        listener.stop()
    lines = stream.getvalue().strip().splitlines()
    assert len(lines) == 1
    doc = json.loads(lines[0])
    assert doc["event"] == "fault_latched" and doc["level"] == "error" and doc["trial_id"] == "abc123"
    assert doc["details"] == {"value_rad_s": 13.2, "limit_rad_s": 12.0, "q_rad": [0.0, 0.0], "bad": None}
    assert doc["ts"].endswith("+00:00")
