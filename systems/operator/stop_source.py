"""``StopSource``: the software STOP as a port, read by the RcmController's ``hold`` input every control period.

The :class:`~lapclip.systems.operator.stop.StopSwitch` is pressed from any thread (the operator's page, a
terminal key, a scripted test); this system reads it whenever its outputs are evaluated at a new time, which
the controller does at each of its 1 kHz updates, so the arm holds at the first control step after a press
(docs/architecture.md, "The operator's station"). Reading a latch costs a lock and a bool: a run with no STOP
pressed pays about a microsecond per control step.
"""

from __future__ import annotations

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from lapclip.systems.operator.stop import StopSwitch


class StopSource(LeafSystem):
    """The STOP latch as outputs.

    .. pydrake_system::

        name: StopSource
        output_ports:
        - hold
        - by

    ``hold`` (abstract bool): the switch is pressed. ``by`` (abstract str): who pressed it ("" when not
    pressed). Both are recomputed at every new time (their only prerequisite is time), never cached across
    steps.

    Args:
        switch: the run's StopSwitch (shared with the gate and the operator).
    """

    def __init__(self, switch: StopSwitch):
        super().__init__()
        if not isinstance(switch, StopSwitch):
            raise TypeError(f"StopSource needs a StopSwitch, got a {type(switch).__name__}")
        self.switch = switch
        ticket = {self.time_ticket()}
        self.DeclareAbstractOutputPort("hold", lambda: AbstractValue.Make(False),
                                       lambda c, o: o.set_value(switch.pressed()), prerequisites_of_calc=ticket)
        self.DeclareAbstractOutputPort("by", lambda: AbstractValue.Make(""),
                                       lambda c, o: o.set_value(switch.pressed_by()), prerequisites_of_calc=ticket)
