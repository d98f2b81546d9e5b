"""The stack as the launcher runs it: the model (:mod:`services.common.stack`) plus the
template values that come from the services themselves."""

from __future__ import annotations

from typing import Any

from services.common.stack import Stack
from services.fuzzy.controller import ControllerSettings


def launch_values(stack: Stack, **overrides: Any) -> dict[str, str]:
    """``stack.variables(**overrides)`` and ``min_dwell``: the fuzzy controller's own default
    (its one home) unless given."""
    values = stack.variables(**overrides)
    values.setdefault("min_dwell", f"{ControllerSettings().min_dwell:g}")
    return values
