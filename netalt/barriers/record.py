"""The barriers' recorder: what they did at every step, saved in the trajectory."""
from __future__ import annotations

from ..recorders import Recorder

__all__ = ["BarrierFields"]


class BarrierFields(Recorder):
    """``barrier_h_min (B,)``: the smallest barrier value; ``barrier_resolved``, ``rule_relaxed``,
    ``barrier_violated (B, n)`` bool: re-solved with the rows, rule relaxed for the barrier, a row
    still failing at the applied input; ``barrier_held_dev``, ``barrier_uncovered (B, n)``: the
    output's deviation within the held step the sampled-data margin allowed for, and by how much the
    applied command's exceeds it (see :class:`~netalt.barriers.BarrierOutput`).

    :func:`netalt.simulate` adds it whenever the filter has barriers; it also writes the barriers'
    tables to ``meta["barriers"]`` (:func:`~netalt.barriers.shapes.describe_barriers`), from which
    figures and Rerun draw obstacles, walls and distance circles.
    """

    fields = ("barrier_h_min", "barrier_resolved", "rule_relaxed", "barrier_violated", "barrier_held_dev",
              "barrier_uncovered")

    def start(self, run):
        from .shapes import describe_barriers

        run.meta.setdefault("barriers", describe_barriers(run.filt.barriers))

    def step(self, k, s):
        b = s.out.barrier
        return dict(barrier_h_min=b.h_min, barrier_resolved=b.resolved, rule_relaxed=b.rule_relaxed,
                    barrier_violated=b.violated, barrier_held_dev=_or_zeros(b.held_dev, b),
                    barrier_uncovered=_or_zeros(b.uncovered, b))


def _or_zeros(t, b):
    """``t``, or zeros of the agents' shape ``(B, n)`` where it was not computed."""
    return b.violated.new_zeros(b.violated.shape, dtype=b.h_min.dtype) if t is None else t
