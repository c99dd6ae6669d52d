"""Configuration of the operator gate and the operators that drive it (docs/architecture.md, "The diagram")."""


from dataclasses import dataclass, field


@dataclass
class ClipAdjustment:
    """A scripted operator's adjustment of one target before approving it."""

    # Vessel ("cystic_duct" or "cystic_artery") and target index (0, 1, 2 from the gallbladder neck).
    vessel: str = "cystic_duct"
    index: int = 0
    # Signed move along the vessel's spline, m (positive: towards the common bile duct).
    shift_m: float = 0.0


@dataclass
class OperatorConfig:
    """Who approves the plans, and in which order the clips go on."""

    # "scripted" (approves from this config; re-acquires when a spline is missing), "terminal"
    # (prompts on stdin), "page" (lapclip's operator page in a browser, systems/operator/station/) or
    # "meshcat" (buttons in the Meshcat page: the minimal fallback).
    kind: str = "scripted"
    # Clip order as "vessel:index" strings; empty: the paper's order, duct then artery, each from
    # index 0 (gallbladder side) to 2.
    order: list[str] = field(default_factory=list)
    # Target adjustments applied before approval.
    adjustments: list[ClipAdjustment] = field(default_factory=list)
    # Re-acquisitions allowed per clip before the operator gives the clip up.
    max_reacquisitions: int = 3
    # Stop after this many clips (0: all six). Tests use 1 for a short run.
    max_clips: int = 0
    # Scripted operator: answer "swap" (exchange perception's duct and artery) at the first target
    # review, as an operator who sees that the network named the two tubes the other way round.
    swap_identity: bool = False
    # Seconds the simulated operator takes to look at a plan before approving it (simulation time).
    review_time_s: float = 0.05
    # The operator's page (kind "page"): the IPv4 address or interface name it listens on, and its port
    # (0: any free port). Only this machine's loopback unless allow_remote, which opens the page (and the
    # Meshcat view) on that one address and requires the token printed in the page's URL.
    listen: str = "127.0.0.1"
    port: int = 7100
    allow_remote: bool = False

    def validate(self) -> None:
        """Raises ValueError, naming the field first, for a count or time no operator can keep."""
        import math

        if self.max_clips < 0:
            raise ValueError(f"max_clips must be >= 0 (0: all six), got {self.max_clips}")
        if self.max_reacquisitions < 0:
            raise ValueError(f"max_reacquisitions must be >= 0, got {self.max_reacquisitions}")
        if not (math.isfinite(self.review_time_s) and self.review_time_s >= 0):
            raise ValueError(f"review_time_s must be a number of seconds >= 0, got {self.review_time_s}")
        if not (isinstance(self.port, int) and 0 <= self.port <= 65535):
            raise ValueError(f"port must be a TCP port 0..65535 (0: any free one), got {self.port}")
        if not self.allow_remote and str(self.listen).strip() not in ("127.0.0.1", "localhost", "lo"):
            raise ValueError(f"listen '{self.listen}' opens the operator's page beyond this machine: set "
                             "operator.allow_remote: true (lapclip simulate/run --listen), which requires a token")
