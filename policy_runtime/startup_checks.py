"""Every start-up self-check in one call: the arm model's kinematics and each actor's
(``g1reach check``; the service runs the actor's when it loads it)."""

from __future__ import annotations

from policy_runtime.actor import PAPER_POLICY_NAME, PolicyCardError, default_policy_path, load_actor, models_dir
from policy_runtime.selfcheck import SelfCheckError, arm_kinematics_check


def run_all_checks(policy_paths: list | None = None, torch_check: bool | None = None) -> tuple[list[dict], str | None]:
    """Every start-up self-check: the arm model's kinematics, then each actor's (default: the
    shipped default and the paper's). Returns ([{"artifact", **CheckResult}], the first
    failure's message or None); a failing actor's remaining checks are not run."""
    out: list[dict] = []
    fk = arm_kinematics_check()
    out.append({"artifact": "arm model", **fk.to_dict()})
    failure = None if fk.passed else f"self-check {fk.name!r} failed: {fk.max_abs_diff:.3g} > {fk.tolerance:.3g}. {fk.hint}"
    paths = policy_paths or [default_policy_path(), models_dir() / f"{PAPER_POLICY_NAME}.pt"]
    for p in paths:
        try:
            actor = load_actor(p, torch_check=torch_check)
        except SelfCheckError as exc:
            out.append({"artifact": str(p), **exc.result.to_dict()})
            failure = failure or str(exc)
            continue
        except (PolicyCardError, FileNotFoundError) as exc:
            out.append({"artifact": str(p), "name": "load", "passed": False, "what": "load the artifact and its card",
                        "hint": str(exc)})
            failure = failure or str(exc)
            continue
        out += [{"artifact": str(p), **r.to_dict()} for r in actor.checks]
    return out, failure
