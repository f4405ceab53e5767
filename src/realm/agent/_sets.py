"""Queries about zero, one or several objects: set voting over views ("all the mugs", "the bowl and the
spoon", "the knife" when there is none).

A set query (``Agent.query(sentence, targets="many")``) asks every view with the multi-target prompt
(:meth:`realm.models.MultiGrounder.ground_multi`; a grounder without it answers through ``ground``,
one box at most). Each box of a view's answer becomes a mask (the segmenter) and an instance id (the
rendered id map, :func:`realm.agent._lmseg.id_under_mask`, as LMSeg does for one box), so a view's
answer is a SET of ids (an id boxed twice counts once).

**The set rule** (:func:`set_vote`). Over the global views asked (plus the fallback views, when no
global view named any id), id ``i`` has ``votes[i]`` (views whose set holds it) and ``shown[i]``
(views whose rendered id map shows it with at least ``QueryConfig.min_id_pixels`` pixels and at least
``SetConfig.shown_share`` of the view's pixels, or that voted for it). ``i`` is a target when

    votes[i] >= SetConfig.min_votes   and   votes[i] / shown[i] >= SetConfig.vote_share.

An id that misses the rule but has ``votes[i] / shown[i] >= SetConfig.verify_share`` (at most
``SetConfig.verify_candidates`` of them, best share first) is verified: close-ups around it are asked
again with the multi-target prompt; a close-up whose id map shows it adds to ``shown[i]``, one whose
answer holds it to ``votes[i]``; the rule is then applied once more. A wrong answer (a distractor
boxed in a target's place) or a box hallucinated for an absent object lands on different ids in
different views, so it rarely gathers ``vote_share`` of the views that show the id it lands on; a
target is boxed in most views that show it.

**Not found is an answer.** When every view answered "absent" (or unusably), or when no id satisfies
the rule, the result says not found (``found=False``, ``absent=True``) with the model's explanation.

**Per target**: coarse mask (the identity field's label), local stage (target-seeing candidate views
and close-ups, asked ONCE for all targets with the multi-target prompt; each view's mask for a target
is the box mask naming it, or the one agreeing best with its coarse region) and refinement of every
target in ONE batched optimisation (:func:`realm.agent._refine.refine_masks`: each target keeps its own
crop windows, candidates and loss; one Adam and one backward per step over all of them, so each target
gets exactly the mask it would get refined alone). The result carries the targets
(:class:`realm.agent._set_query.SetTarget`) and their union (``mask3d``).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

from realm._util import bounded, check_bounds

TargetMode = Literal["one", "many", "auto"]
"""How many objects a query may name: "one" (the single-object path, exactly as before), "many" (set
voting, zero or more targets), "auto" ("many" when the sentence asks for several, see :func:`wants_many`)."""

TARGET_MODES: tuple[str, ...] = ("one", "many", "auto")

_MANY_RE = re.compile(
    r"\b(all|every|each|both|several|two|three|four|five|six|seven|eight|nine|ten|and)\b", re.IGNORECASE
)


def wants_many(sentence: str) -> bool:
    """The "auto" rule: True when ``sentence`` has a word asking for several objects (all, every, each,
    both, several, a number two..ten, or "and"). Absent-object questions about one thing ("is there a
    knife?") stay on the single-object path; ask them with ``targets="many"`` to get "not found"."""
    return bool(_MANY_RE.search(sentence))


@dataclass(frozen=True)
class SetConfig:
    """The set rule of multi-target queries (module notes of :mod:`realm.agent._sets`)."""

    vote_share: float = bounded(0.5, gt=0.0, le=1.0)
    """An id is a target when voted in at least this share of the views asked that show it."""
    min_votes: int = bounded(2, ge=1)
    """... and in at least this many views (one stray box never makes a target)."""
    verify_share: float = bounded(0.2, gt=0.0)
    """Ids below the rule with at least this share get verification close-ups (>= 1: never)."""
    verify_candidates: int = bounded(4, ge=0)
    """At most this many ids (best share first) are verified."""
    verify_views: int = bounded(6, ge=0)
    """Verification close-ups per verified id (in one round: at most ``verify_candidates`` times this
    many calls). An id near the rule's share needs this many more views before its share says which side
    it is on (docs/BENCHMARKS.md, full suite at p = 0.3: target recall 87.9 % with 3 close-ups, 94.7 %
    with 6)."""
    max_targets: int = bounded(8, ge=1)
    """At most this many targets (most votes first) are kept."""
    shown_share: float = bounded(0.001, ge=0.0, lt=1.0)
    """A view counts as showing an id (the rule's denominator) only when the id covers at least this
    share of the view's pixels (and ``QueryConfig.min_id_pixels``): a grounder seldom names an object
    smaller than that (0.1 % of a 1-Mpx image is about one 28-px patch of Qwen2.5-VL), so such a view is
    no evidence against it (0: the pixel count alone)."""

    def __post_init__(self) -> None:
        check_bounds(self)


# ------------------------------------------------------------------------------------------ the rule


@dataclass(frozen=True)
class SetVote:
    """The outcome of :func:`set_vote`."""

    accepted: tuple[int, ...]
    """Ids satisfying the rule, most votes first (then best share, then smaller id)."""
    undecided: tuple[int, ...]
    """Ids missing the rule with share >= ``verify_share``, best share first (at most
    ``verify_candidates``)."""
    share: dict[int, float]
    """votes / shown of every voted id."""


def set_vote(votes: Mapping[int, int], shown: Mapping[int, int], cfg: SetConfig) -> SetVote:
    """Apply the set rule (module notes) to ``votes`` (id -> views naming it) and ``shown`` (id -> views
    showing it; an id voted in more views than it is shown in counts as shown in those)."""
    share = {i: v / max(shown.get(i, 0), v, 1) for i, v in votes.items() if v > 0}
    rank = sorted(share, key=lambda i: (-votes[i], -share[i], i))
    accepted = [i for i in rank if votes[i] >= cfg.min_votes and share[i] >= cfg.vote_share]
    rest = sorted((i for i in share if i not in accepted), key=lambda i: (-share[i], -votes[i], i))
    undecided = [i for i in rest if share[i] >= cfg.verify_share][: cfg.verify_candidates]
    return SetVote(tuple(accepted[: cfg.max_targets]), tuple(undecided), share)
