"""Running a fuzz: hypothesis drives a target's harness for a number of examples or a time, and the findings are
reported (:func:`run_target`, :func:`format_reports`)."""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

from hypothesis import HealthCheck, Phase, Verbosity, given, settings
from hypothesis import seed as hypothesis_seed

from flightstack.fuzz.harnesses import TARGETS, Harness
from flightstack.fuzz.inputs import Input

__all__ = ["FuzzReport", "format_reports", "run_target"]


_ROUND_EXAMPLES = 50  # examples per hypothesis run of a timed fuzz
_MAX_FINDINGS = 5


@dataclass
class FuzzReport:
    """What a fuzz run of one target did.

    Attributes
    ----------
    target : str
    examples, datagrams, markers : int
        Examples run (hypothesis's replays while shrinking included), datagrams and markers fed.
    seconds : float
        Wall-clock time.
    findings : list of str
        Failed checks and unexpected exceptions, each with its (shrunk) failing example.
    """

    target: str
    examples: int = 0
    datagrams: int = 0
    markers: int = 0
    seconds: float = 0.0
    findings: list[str] = field(default_factory=list)


@contextlib.contextmanager
def _muted_logs() -> Iterator[None]:
    logger = logging.getLogger("flightstack")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def _describe(exc: BaseException) -> list[str]:
    """One text per failure (hypothesis raises a group when it found several distinct ones)."""
    group = getattr(exc, "exceptions", None)
    if group:
        return [text for sub in group for text in _describe(sub)]
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    lines = [f"{type(exc).__name__}: {first}"]
    lines += [note for note in getattr(exc, "__notes__", []) if "Falsifying" in note or "Failing" in note]
    text = "\n".join(lines)
    return [text if len(text) <= 2000 else text[:1997] + "..."]


def _hypothesis_run(harness: Harness, max_examples: int, seed: int | None, shrink: bool) -> None:
    phases = [phase for phase in Phase if shrink or phase is not Phase.shrink]

    @settings(max_examples=max_examples, derandomize=seed is None, database=None, deadline=None, phases=phases,
              suppress_health_check=list(HealthCheck), verbosity=Verbosity.normal, print_blob=False)
    @given(harness.examples())
    def fuzz(example: list[Input]) -> None:
        harness.feed(example)

    if seed is not None:
        fuzz = hypothesis_seed(seed)(fuzz)
    fuzz()


def run_target(name: str, *, max_examples: int = 100, seconds: float | None = None, seed: int = 0,
               shrink: bool = True) -> FuzzReport:
    """Fuzz one target.

    Parameters
    ----------
    name : str
        A key of :data:`TARGETS`.
    max_examples : int, optional
        Without ``seconds``: one deterministic hypothesis run (``derandomize``) of this many examples.
    seconds : float, optional
        Fuzz for about this long instead: runs of 50 examples with seeds ``seed``, ``seed + 1``, ... until the time
        is up (the last run is finished).
    seed : int, optional
        First seed of a timed fuzz.
    shrink : bool, optional
        Shrink a failing example to a small one before reporting it (hypothesis's shrink phase).

    Returns
    -------
    FuzzReport
    """
    report = FuzzReport(name)
    start = time.perf_counter()
    harness: Harness | None = None
    round_seed = seed
    with _muted_logs():
        try:
            while True:
                if harness is None:
                    harness = TARGETS[name]()
                try:
                    _hypothesis_run(harness, max_examples if seconds is None else _ROUND_EXAMPLES,
                                    None if seconds is None else round_seed, shrink)
                except Exception as exc:  # a finding: record it, start afresh (the harness may be broken)
                    report.findings = (report.findings + _describe(exc))[:_MAX_FINDINGS]
                    report.examples, report.datagrams, report.markers = _add(report, harness)
                    harness.close()
                    harness = None
                round_seed += 1
                if seconds is None or time.perf_counter() - start >= seconds \
                        or len(report.findings) >= _MAX_FINDINGS:
                    break
        finally:
            if harness is not None:
                report.examples, report.datagrams, report.markers = _add(report, harness)
                harness.close()
    report.seconds = time.perf_counter() - start
    return report


def _add(report: FuzzReport, harness: Harness) -> tuple[int, int, int]:
    s = harness.stats
    return report.examples + s["examples"], report.datagrams + s["datagrams"], report.markers + s["markers"]


def format_reports(reports: Sequence[FuzzReport]) -> str:
    """A table of fuzz reports, one line per target, then every finding."""
    lines = [f"{'target':<11} {'examples':>9} {'datagrams':>10} {'markers':>8} {'seconds':>8} {'findings':>8}"]
    for r in reports:
        lines.append(f"{r.target:<11} {r.examples:>9} {r.datagrams:>10} {r.markers:>8} {r.seconds:>8.1f} "
                     f"{len(r.findings):>8}")
    for r in reports:
        for finding in r.findings:
            lines.append(f"\n{r.target}: {finding}")
    return "\n".join(lines)
