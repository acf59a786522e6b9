"""Plain sentences for a re-plan step: why it executed what it executed (the viewer's "Why" box)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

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
    if v.selection == "skipped":
        spread = f" (spread {v.fps_spread:.4g})" if v.fps_spread is not None else ""
        pick = (
            "candidate 0, the base draw, was executed"
            if v.chosen == 0
            else f"candidate {v.chosen}, the one continuing the previous chunk, was carried on and executed"
        )
        return [
            f"The adaptive trigger skipped the world model and critic: the K={k} candidates agreed within "
            f"the session's skip_spread{spread}, or the learned trigger (skip_score) judged the choice "
            f"unlikely to change the episode, so {pick}. Not a fallback: there was nothing worth choosing "
            "between."
        ]
    if v.chosen < 0 or v.chosen >= k or v.pairwise is None:
        return [
            f"Candidate {v.chosen} was executed, but this step's records hold no vote matrix to explain it."
        ]
    voted = v.voted or list(range(k))
    m = len(voted)
    out.append(
        f"The policy drew {n if n is not None else 'N'} action chunks; farthest-point sampling kept K={k} "
        f"diverse candidates; the world model predicted each one's terminal frame and the critic compared "
        f"all {m * (m - 1) // 2} pairs of those frames."
    )
    if m < k:
        out[-1] = out[-1].replace("each one's terminal frame", "the terminal frames")
        out.append(
            f"Reduced tournament: the adaptive trigger judged the choice to matter little, so only the "
            f"first {m} of the {k} candidates ({', '.join(map(str, voted))}) were predicted and voted on "
            "(trigger_k)."
            if v.selection == "reduced"
            else f"Anytime tournament: only {m} of the {k} candidates' predictions "
            f"({', '.join(map(str, voted))}) arrived by the world model's cut-off; the vote was among them."
        )
    winner = voted[tournament(v.pairwise[np.ix_(voted, voted)]).winner]
    if v.kept_base and v.chosen == 0 and winner != 0:
        margin = f"{v.switch_margin:+.3f}" if v.switch_margin is not None else "too small"
        out.append(
            f"Candidate {winner} won the tournament, but it beat candidate 0 by a margin of {margin} "
            "(P - 0.5), under the session's switch_delta: the conservative switch kept candidate 0."
        )
        return out
    if v.chosen != winner and v.seam_distances is not None and 0 <= v.chosen < len(v.seam_distances):
        d = v.seam_distances
        out.append(
            f"Candidate {winner} won the vote; candidate {v.chosen} was executed instead: seam-aware "
            f"selection preferred its first actions, {d[v.chosen]:.3g} (RMS) from the previous chunk's "
            f"unexecuted tail against {d[winner]:.3g} (a tie-break, or the seam weight)."
        )
        return out
    if v.chosen != winner:
        out.append(
            f"Warning: the tournament over the recorded matrix picks candidate {winner}, not the "
            f"recorded choice {v.chosen}."
        )
    c = v.candidates[v.chosen]
    beaten = [o for o in range(k) if o != c.index and v.pairwise[c.index, o] > 0.5]
    lost = [o for o in range(k) if o != c.index and v.pairwise[c.index, o] < 0.5]
    out.append(
        f"Candidate {c.index} (policy sample #{c.sample_index}) won the tournament with "
        f"{c.votes:g} of {m - 1} votes: it beat "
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
    return out
