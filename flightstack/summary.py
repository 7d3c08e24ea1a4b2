"""A run's ``summary.json``: the keys a simulation (``flightstack sim``) and a flight (``flightstack fly``) share.

:class:`RunSummary` types the common part once; each kind of run adds its own keys in ``extra`` (a simulation its
seed, time limit and pair table, a flight its legs, onboard processes and exit codes). Readers (the campaign, the
fault judges, replay) take the file as JSON, so the summary is written with :func:`write_summary`, as one object.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from flightstack.stats import sample_stats

if TYPE_CHECKING:
    from flightstack.config import MissionConfig

__all__ = ["RUN_KINDS", "RunSummary", "write_summary"]

#: What produced a run folder.
RUN_KINDS = ("sim", "fly")


@dataclass
class RunSummary:
    """The summary every run writes.

    Attributes
    ----------
    kind : str
        ``"sim"`` or ``"fly"``.
    mission, mission_file : str, str or None
        The mission's name and file.
    duration_s : float or None
        Simulated (world) time of the run, s.
    stop_reason : str
        Why it ended.
    vehicles, vehicle_ids, obstacles
        The team and the number of obstacles.
    violations, collisions : int or None
        Safety-distance breaches and contacts, judged on the ground truth (None: not judged).
    min_margin_m : float or None
        Smallest distance minus required distance over every pair, m.
    goals_reached : int
    time_to_goal_s, goal_distance_m : list of float or None
        Per vehicle, in mission order.
    solve_ms : dict
        Control-step time statistics (:func:`flightstack.stats.sample_stats`).
    control_steps, infeasible_steps : int
    status_counts : dict of str to int
        Control steps by NMPC status.
    events : list of dict
        Safety events.
    pairs : dict
        Per pair: kind, required distance, smallest distance.
    controller : dict
        The controller settings (:func:`flightstack.sim.run.controller_summary`).
    wall_s : float or None
        Wall time of the run, s.
    extra : dict
        The keys of one kind of run.
    """

    kind: str
    mission: str
    mission_file: str | None
    duration_s: float | None
    stop_reason: str
    vehicles: int
    vehicle_ids: list[int]
    obstacles: int
    violations: int | None
    collisions: int | None
    min_margin_m: float | None
    goals_reached: int
    time_to_goal_s: list[float | None]
    goal_distance_m: list[float | None]
    solve_ms: dict[str, Any]
    control_steps: int
    infeasible_steps: int
    status_counts: dict[str, int]
    events: list[dict[str, Any]]
    pairs: dict[str, Any]
    controller: dict[str, Any]
    wall_s: float | None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in RUN_KINDS:
            raise ValueError(f"kind must be one of {RUN_KINDS}, got {self.kind!r}")
        clash = set(self.extra) & {f.name for f in dataclasses.fields(self)}
        if clash:
            raise ValueError(f"extra keys {sorted(clash)} are common keys of a run summary")

    @classmethod
    def of_mission(cls, kind: str, mission: MissionConfig, *, solve_ms: Sequence[float],
                   statuses: Mapping[str, int], infeasible_steps: int, controller: dict[str, Any],
                   **values: Any) -> RunSummary:
        """A summary with the mission's identity, team and control-step statistics filled in from ``solve_ms``
        (ms, one per control step) and ``statuses``; ``values`` are the other common fields, and any key that is
        not one goes to ``extra``."""
        names = {f.name for f in dataclasses.fields(cls)}
        common = {k: v for k, v in values.items() if k in names}
        extra = {k: v for k, v in values.items() if k not in names}
        return cls(kind=kind, mission=mission.name,
                   mission_file=str(mission.source) if mission.source is not None else None,
                   vehicles=mission.n_vehicles, vehicle_ids=[e.id for e in mission.vehicles],
                   obstacles=len(mission.obstacles), solve_ms=sample_stats(list(solve_ms)),
                   control_steps=len(solve_ms), infeasible_steps=int(infeasible_steps),
                   status_counts=dict(sorted(statuses.items())), controller=controller, extra=extra, **common)

    def as_dict(self) -> dict[str, Any]:
        """The JSON object: the common keys, then the kind's own."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "extra"}
        return {**out, **self.extra}


def write_summary(path: Path, summary: RunSummary, *, lenient: bool = False) -> dict[str, Any]:
    """Write ``summary`` to ``path`` as one JSON object (indented, newline-terminated) and return that object.

    A value JSON cannot hold raises, unless ``lenient`` (a summary that carries other processes' reports, which a
    failed process may have left incomplete): then non-finite numbers are written as they are and other values as
    null.
    """
    data = summary.as_dict()
    with path.open("w") as stream:
        json.dump(data, stream, indent=2, allow_nan=lenient, default=(lambda v: None) if lenient else None)
        stream.write("\n")
    return data
