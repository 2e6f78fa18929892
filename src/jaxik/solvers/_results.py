"""Result codes of an IK solve (an `eqx.Enumeration`: values are the messages)."""

from __future__ import annotations

import equinox as eqx

__all__ = ["RESULTS"]


class RESULTS(eqx.Enumeration):
    """Why a solve stopped. `RESULTS[result]` is the message; `successful` is `""`."""

    successful = ""
    max_steps_reached = (
        "the IK solve reached max_steps before converging; the pose is the best one found"
    )
    unreachable = (
        "the IK solve converged but some targets are not reached (unreachable or conflicting "
        "targets); the pose is the best compromise found"
    )
    nonfinite = "a NaN or inf appeared during the IK solve; the pose is the best finite one found"
    nonfinite_input = (
        "NaN or inf in the IK targets, their weights, the skeleton or the initial pose"
    )
    inner_solver_failed = "the wrapped optimistix solver reported a failure"
