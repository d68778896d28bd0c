"""The archive's channels: JSON Schemas (field names with units) of the JSON channels and
the foxglove protobuf message of each protobuf channel (the split: :mod:`telemetry.archive`)."""

from __future__ import annotations


def _num_array(description: str, n: int | None = None, item: str = "number") -> dict:
    s: dict = {"type": "array", "items": {"type": [item, "null"]}, "description": description}
    if n is not None:
        s["minItems"] = s["maxItems"] = n
    return s


def _nullable(schema: dict) -> dict:
    """``schema`` that also admits null."""
    return {**schema, "type": [schema["type"], "null"]}


def _num(description: str, kind: str = "number") -> dict:
    return {"type": [kind, "null"], "description": description}


_TICK = {"tick": _num("control tick since trial start", "integer"), "t_s": _num("trial time [s]")}


def _object(title: str, props: dict) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
            "properties": {**_TICK, **props}, "required": list(_TICK) + list(props)}


POWER_TERMS = ("mechanical", "copper", "coulomb", "viscous", "interaction")

#: JSON channels: topic -> (schema name, JSON Schema).
JSON_CHANNELS: dict[str, tuple[str, dict]] = {
    "/joint_state": ("g1reach.JointState", _object("g1reach.JointState", {
        "q_rad": _num_array("measured joint positions [rad], arm.JOINT_NAMES order", 7),
        "dq_rad_s": _num_array("measured joint velocities [rad/s]", 7),
        "tau_nm": _num_array("measured joint torques [N m]", 7),
    })),
    "/command": ("g1reach.JointCommand", _object("g1reach.JointCommand", {
        "q_target_rad": _num_array("commanded joint positions after safety shaping [rad]", 7),
        "dq_cmd_rad_s": _num_array("commanded joint velocities [rad/s]", 7),
        "kp_nm_per_rad": _num_array("PD stiffness [N m/rad]", 7),
        "kd_nm_s_per_rad": _num_array("PD damping [N m s/rad]", 7),
        "tau_ff_nm": _num_array("feed-forward torque [N m]", 7),
        "clamped": _num_array("joint command clamped by the safety pipeline", 7, "boolean"),
    })),
    "/policy/observation": ("g1reach.Observation", _object("g1reach.Observation", {
        "observation": _num_array("policy observation vector (policy_runtime.observation layout)"),
    })),
    "/policy/action": ("g1reach.Action", _object("g1reach.Action", {
        "action": _num_array("policy action in [-1, 1] (policy_runtime.action layout)"),
    })),
    "/power": ("g1reach.Power", _object("g1reach.Power", {
        "terms_w": {"type": "object", "description": "power model terms [W]",
                    "properties": {k: _num(f"{k} power [W]") for k in POWER_TERMS}},
        "total_w": _num("total modelled electrical power [W]"),
        "measured_w": _num("measured power [W], null when the backend has no power sensing"),
        "energy_j": _num("cumulative modelled energy since trial start [J]"),
    })),
    "/tracking": ("g1reach.Tracking", _object("g1reach.Tracking", {
        "position_error_m": _num("|p_target - p_ee| [m]"),
        "orientation_error_rad": _num("|Log(R_target R_ee^T)| [rad]"),
    })),
    "/loop_timing": ("g1reach.LoopTiming", _object("g1reach.LoopTiming", {
        "lateness_s": _num("wake-up time minus the tick's absolute deadline [s]"),
        "compute_s": _num("read-to-write compute time of the tick [s]"),
    })),
    "/health": ("g1reach.Health", _object("g1reach.Health", {
        "winding_c": _num_array("winding temperature the guards use per arm joint [degC]", 7),
        "casing_c": _num_array("casing temperature the guards use [degC]", 7),
        "source": {"type": "string", "description": "measured (the robot's MotorState_) or model (power.thermal)"},
        "model_winding_c": _num_array("the thermal model's winding temperature [degC]", 7),
        "motorstate": _nullable(_num_array("arm motors' error bits (MotorState_.motorstate); null without a robot", 7, "integer")),
        "mode_machine": _num("robot type the robot reports; null without a robot", "integer"),
        "waist_q_rad": _nullable(_num_array("waist yaw, roll, pitch [rad]; null without a robot", 3)),
        "pelvis_tilt_rad": _num("pelvis tilt from the vertical (IMU) [rad]; null without a robot"),
        "battery": {"type": ["object", "null"], "description": "latest rt/lf/bmsstate reading (soc_pct [%], voltage_v, current_a, age_s)"},
    })),
    "/battery": ("g1reach.Battery", _object("g1reach.Battery", {
        "voltage_v": _num("pack voltage [V] (BmsState_.bmsvoltage[0] x the configured scale)"),
        "current_a": _num("pack current, discharge positive [A] (BmsState_.current x the configured scale)"),
        "soc_pct": _num("state of charge [%] (BmsState_.soc)"),
    })),
    "/result": ("g1reach.TrialResult", {
        "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "g1reach.TrialResult",
        "type": "object", "description": "policy_runtime.loop.TrialOutcome.to_dict() plus service fields",
    }),
}

#: Protobuf channels: topic -> foxglove message class name (foxglove.messages).
PROTOBUF_CHANNELS: dict[str, str] = {
    "/ee/pose": "PoseInFrame",        # EE pose from FK of the measured q, per tick
    "/ee/target": "PoseInFrame",      # target pose, once at trial start
    "/tf": "FrameTransforms",         # pelvis -> every body frame, per tick
    "/tf_static": "FrameTransforms",  # pelvis -> target, once at trial start
    "/events": "Log",                 # trial start/end and safety events
}


def foxglove_messages():
    """The foxglove message module (imported lazily: a Rust extension)."""
    from foxglove import messages

    return messages
