"""The barriers' recorder: what they did at every step, saved in the trajectory."""
from __future__ import annotations

from ..recorders import Recorder

__all__ = ["BarrierFields"]


class BarrierFields(Recorder):
    """``barrier_h_min (B,)``: the smallest barrier value; ``barrier_resolved``, ``rule_relaxed``,
    ``barrier_violated (B, n)`` bool: re-solved with the rows, rule relaxed for the barrier, a row
    still failing at the applied input (see :class:`~netalt.barriers.BarrierOutput`).

    :func:`netalt.simulate` adds it whenever the filter has barriers; it also writes the barriers'
    tables to ``meta["barriers"]`` (:func:`~netalt.barriers.shapes.describe_barriers`), from which
    figures and Rerun draw obstacles, walls and distance circles.
    """

    fields = ("barrier_h_min", "barrier_resolved", "rule_relaxed", "barrier_violated")

    def start(self, run):
        from .shapes import describe_barriers

        run.meta.setdefault("barriers", describe_barriers(run.filt.barriers))

    def step(self, k, s):
        b = s.out.barrier
        return dict(barrier_h_min=b.h_min, barrier_resolved=b.resolved, rule_relaxed=b.rule_relaxed,
                    barrier_violated=b.violated)
