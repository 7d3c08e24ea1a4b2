"""What a preflight reports: the checks in report order, each check's result, the report and its text form."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = ["CHECKS", "CheckResult", "PreflightReport", "format_report", "skip_result"]


#: The checks, in report order.
CHECKS = ("autopilot", "version", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "EKF2_EV_CTRL", "EKF2_HGT_REF", "THR_MDL_FAC",
          "mocap", "mocap_latency", "vision", "neighbours", "clock", "cpu")


@dataclass(frozen=True)
class CheckResult:
    """One preflight item.

    Attributes
    ----------
    name : str
        One of :data:`CHECKS`.
    status : str
        ``"pass"``, ``"fail"`` or ``"skip"`` (does not apply, or its input is missing).
    detail : str
        What was seen.
    fix : str
        What to do when it failed.
    data : dict
        The measured numbers.
    """

    name: str
    status: str
    detail: str
    fix: str = ""
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PreflightReport:
    """All results of one preflight.

    Attributes
    ----------
    site : str
    vehicle_id : int
    mission : str or None
    results : tuple of CheckResult
    """

    site: str
    vehicle_id: int
    mission: str | None
    results: tuple[CheckResult, ...]

    @property
    def ok(self) -> bool:
        """Whether no check failed."""
        return not self.failed

    @property
    def failed(self) -> list[str]:
        """Names of the failed checks."""
        return [r.name for r in self.results if r.status == "fail"]

    def result(self, name: str) -> CheckResult:
        """The result of check ``name``."""
        return next(r for r in self.results if r.name == name)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"ok": self.ok, "site": self.site, "vehicle_id": self.vehicle_id, "mission": self.mission,
                "failed": self.failed, "checks": [asdict(r) for r in self.results]}


def format_report(report: PreflightReport) -> str:
    """The report as aligned text lines: ``PASS name: detail`` and an indented ``fix:`` line for failures."""
    lines = [f"preflight of vehicle {report.vehicle_id} in site {report.site!r}"
             + (f" for mission {report.mission!r}" if report.mission else "")]
    width = max(len(name) for name in CHECKS)
    for r in report.results:
        lines.append(f"  {r.status.upper():4} {r.name:<{width}}  {r.detail}")
        if r.status == "fail" and r.fix:
            lines.append(f"       {'':<{width}}  fix: {r.fix}")
    lines.append("all checks passed" if report.ok else f"FAILED: {', '.join(report.failed)}")
    return "\n".join(lines)


def skip_result(name: str, why: str) -> CheckResult:
    """A ``skip`` result of check ``name``: it does not apply, or its input is missing (``why``)."""
    return CheckResult(name, "skip", why)
