"""Plain sentences for a re-plan step: why it executed what it executed (the viewer's "Why" box)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from services.orchestrator.selection import tournament

if TYPE_CHECKING:
    from services.viewer.model import StepView

REASONS = {
    "world_model_deadline": (
        "the world model did not predict the candidates' terminal frames within the step deadline"
    ),
    "world_model_error": "the world model failed or returned malformed frames",
    "world_model_shed": (
        "the world model was too busy to predict the candidates within the step's time left, and said so at once"
    ),
    "critic_deadline": "the critic did not answer every pairwise comparison within the step deadline",
    "critic_error": "the critic failed or returned malformed probabilities",
    "no_models": "no world model or critic is configured on the server",
}


def explain(v: StepView) -> list[str]:
    """Plain sentences: why this step executed what it executed."""
    k, n = len(v.candidates), v.num_samples
    if not v.steering:
        return ["Steering was off for this session: the base policy's single sample was executed."]
    out: list[str] = []
    if v.fallback:
        why = REASONS.get(v.reason, f"reason code {v.reason!r}")
        which = (
            "candidate 0, an unselected i.i.d. draw from the policy"
            if k
            else "the policy's first sample, an i.i.d. draw (no candidates were formed)"
        )
        out.append(
            f"Fell back to the base sample: {why} ({v.reason}). The executed chunk is {which}; "
            f"no candidate was chosen."
        )
        if v.detail:
            out.append(f"Server detail: {v.detail}")
        if v.pairwise is None and k:
            out.append(
                "The critic did not finish, so there is no vote matrix for this step."
                if any(c.frame is not None for c in v.candidates)
                else "No predicted frames were recorded for this step (the world model did not answer, "
                "or its frames stayed on a remote replica), so the critic had nothing to compare."
            )
        return out
    if v.chosen < 0 or v.chosen >= k or v.pairwise is None:
        return [
            f"Candidate {v.chosen} was executed, but this step's records hold no vote matrix to explain it."
        ]
    c = v.candidates[v.chosen]
    out.append(
        f"The policy drew {n if n is not None else 'N'} action chunks; farthest-point sampling kept K={k} "
        f"diverse candidates; the world model predicted each one's terminal frame and the critic compared "
        f"all {k * (k - 1) // 2} pairs of those frames."
    )
    beaten = [o for o in range(k) if o != c.index and v.pairwise[c.index, o] > 0.5]
    lost = [o for o in range(k) if o != c.index and v.pairwise[c.index, o] < 0.5]
    out.append(
        f"Candidate {c.index} (policy sample #{c.sample_index}) won the tournament with "
        f"{c.votes:g} of {k - 1} votes: it beat "
        + (", ".join(f"{o} (P={v.pairwise[c.index, o]:.3f})" for o in beaten) or "no one")
        + (
            ("; it lost to " + ", ".join(f"{o} (P={v.pairwise[c.index, o]:.3f})" for o in lost))
            if lost
            else ""
        )
        + "."
    )
    tied = [o.index for o in v.candidates if o.votes == c.votes and o.index != c.index]
    if tied:
        rivals = ", ".join(f"{o} (margin {v.candidates[o].margin:+.3f})" for o in tied)
        if all(abs((v.candidates[o].margin or 0) - (c.margin or 0)) < 1e-9 for o in tied):
            out.append(f"It tied on votes and on probability margin with {rivals}; the lowest index wins.")
        else:
            out.append(
                f"It tied on votes with {rivals} and won the tie-break on its summed probability margin "
                f"{c.margin:+.3f} (sum of P(win) - 0.5 over its opponents)."
            )
    recomputed = tournament(v.pairwise).winner
    if recomputed != c.index:
        out.append(
            f"Warning: the tournament over the recorded matrix picks candidate {recomputed}, not the "
            f"recorded choice {c.index}."
        )
    return out
