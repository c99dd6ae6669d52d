"""Reading input ports in the updates that run at every step."""

from __future__ import annotations


def eval_or(port, context, default):
    """The port's value, or ``default`` where it has none (unconnected, nothing fixed): one Eval in the connected
    case (every update), HasValue only when that fails (a failure of a connected port's source is raised)."""
    try:
        return port.Eval(context)
    except RuntimeError:
        if port.HasValue(context):
            raise
        return default
