"""The camera's pose checked against the instrument it sees (docs/architecture.md "Tool registration").

- ``registration.py``: pure functions: the shaft fitted in a cloud, the correction of X_WC from one or several views.
- ``system.py``: the ToolRegistration LeafSystem (corrects X_WC at each capture request).
- ``check.py``: the last-millimetre check at the align waypoint.
- ``config.py``: CalibrationConfig (the scenario's ``calibration`` block).
"""
