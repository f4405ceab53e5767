"""Configuration of the global-to-local spatial grounding (GLSpaG) agent."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class QueryConfig:
    """Every knob of ``realm query``; defaults follow the REALM paper, except where a field says
    otherwise (verification of close votes, fallback views, sharper local views, refinement of ambiguous
    Gaussians only, a band around the local masks that the refinement loss ignores)."""

    n_cluster: int = 24
    """K-means clusters over the training camera poses (the paper's N_cluster)."""
    n_global: int = 8
    """Global views kept among the cluster representatives (the paper's N_global)."""
    view_sampling: Literal["kmeans", "random"] = "kmeans"
    """How candidate views are chosen: K-means representatives, or uniformly random cameras (ablation)."""
    topk_ids: bool = True
    """Keep the representatives whose id maps show the most distinct ids (False: keep them in cluster order)."""
    use_global: bool = True
    """Vote over several global views; False = one random view only (ablation 'no global stage')."""
    fallback_views: int = 8
    """When no global view grounds the query, this many further cluster representatives (the next by
    distinct ids) are asked before the query ends as not found (0: never; realm addition: an object that
    only a few representatives show, or whose few answers were unusable, is still found)."""
    use_local: bool = True
    """Run the local stage (fresh masks from target-seeing views + close-ups, then refinement)."""
    verify_margin: int = 2
    """When the winning id leads the runner-up by fewer votes than this, the global stage verifies:
    close-ups around each leading candidate are asked again and their answers for those candidates
    vote too (0: never)."""
    verify_candidates: int = 3
    """Candidates (by votes) that get verification close-ups."""
    verify_views: int = 2
    """Verification close-ups per candidate."""
    direction_weight: float = 1.0
    """Weight of the viewing direction against the (scene-normalised) camera centre in K-means."""
    render_max_side: int = 640
    """Views are rendered for the MLLM with their longer side at most this many pixels."""
    min_id_pixels: int = 30
    """An id counts as shown in a view when it covers at least this many pixels."""
    local_scale: float = 2.0
    """Local views and close-ups are rendered at this multiple of the camera resolution (longer side
    still at most ``render_max_side``): the 2D masks that refine the 3D mask are then sharper, as when
    one looks closer."""
    max_local_views: int = 6
    """At most this many cluster representatives that see the target are used locally."""
    n_closeups: int = 2
    """Close-up views synthesised around the target."""
    closeup_fill: float = 0.35
    """A close-up moves the camera toward the target until the target spans this share of the frame's width/height."""
    min_local_iou: float = 0.3
    """A local 2D mask is used only when its IoU with the rendered coarse target region is at least this."""
    steps: int = 50
    """Local refinement steps (Adam on the per-Gaussian mask values, L1 loss)."""
    refine_lr: float = 0.1
    """Adam learning rate of the refinement (on mask logits)."""
    refine_ignore_px: int = 2
    """Background pixels within this many pixels (at the refinement resolution) of a local 2D mask do not
    count in the refinement loss (0: every pixel counts, as the paper; realm addition: tight 2D masks then
    cannot erode the object's edge)."""
    refine_max_side: int = 320
    """Local masks and renders in refinement use at most this many pixels on the longer side."""
    init_logit: float = 2.0
    """Coarse-mask Gaussians start at sigmoid(+init_logit), others at sigmoid(-init_logit)."""
    refine_confidence: float = 0.9
    """Gaussians whose identity-field probability of being (or not being) the target is at least this
    keep their coarse value; only the ambiguous rest (mostly where two objects meet) is refined. 1.0:
    every Gaussian that visibly contributes is refined, as the paper; that lets a few noisy 2D masks
    undo what the field learnt from every training view (on the synthetic room it lowered the mIoU)."""
    threshold: float = 0.5
    """Refined per-Gaussian mask values above this are in the 3D mask."""
    min_refine_weight: float = 0.5
    """Only Gaussians with at least this much blend weight (pixel units) in the local windows are refined."""
    candidate_margin_px: int = 8
    """Gaussians projecting within this margin of a local target region take part in refinement."""
    min_alpha: float = 0.5
    """Rendered id maps are 0 where the opacity is below this."""
    concurrency: int = 8
    """MLLM requests in flight at once (match the server's batch size, e.g. vLLM's ``--max-num-seqs``)."""
    fold_verification: bool = True
    """When the global vote is close, ask the verification close-ups in the same round as the local views
    of the global leader; their votes then decide as before (same views, same rule). When the leader
    stays, the local answers are used; when verification overturns it, the local views of the new
    leader are asked in one more round (False: verification is a round of its own before the local one)."""
    fallback_after: float = 0.5
    """Fallback views are issued speculatively, in the global round, once at least this share of the
    global replies has arrived and none of them grounded the query. They only count when no global view
    grounds it (as when asked afterwards); otherwise their answers are discarded (1.0: only once every
    global reply is in)."""
    drop_decided: bool = False
    """Drop the outstanding global (or verification) replies once they cannot change the outcome: even if
    all of them voted for the runner-up, the leader would stay ahead by at least ``verify_margin`` votes
    (so neither the target nor whether verification runs could change); the result's votes then lack
    the dropped views. Off by default: which replies are dropped depends on their arrival order, so the
    votes and answers of a result would vary run to run (the target does not); the latency benchmark
    turns it on."""
    drop_tail: bool = False
    """End a round without its slow tail (the local round with the verification close-ups folded in, the
    verification round of its own, and the global and fallback rounds unless ``drop_tail_global`` is
    off): once ``tail_quorum`` of its replies are in and every outstanding call has
    run longer than ``tail_grace`` times the median latency of the replies received so far, the
    outstanding calls are cancelled (booked as cancelled calls) and their views count as not grounded (no
    local mask; a close-up's or a global view's vote lost). Off by default: which replies are dropped depends on their
    arrival order, so a result's local masks and refined mask would vary run to run; the latency
    benchmark turns it on."""
    drop_tail_global: bool = True
    """With ``drop_tail``, end the global (and fallback) round without its slow tail too, by the same
    rule; each dropped reply then counts as a possible vote for the runner-up when deciding whether the
    vote is close enough for the verification close-ups (``verify_margin``), so a dropped reply that
    could have changed the target sends the query to verification instead (folded into the local round:
    no extra round). False: only the local and verification rounds drop their tail."""
    tail_quorum: float = 0.75
    """Share of a round's calls whose replies must be in before ``drop_tail`` may end it (1.0: never)."""
    tail_grace: float = 1.5
    """``drop_tail`` drops the outstanding calls once each has run this many times the median latency of
    the round's replies so far (at least 1; above 1 + the server's jitter, so that an ordinary reply is
    not dropped)."""
    prepare_next: bool = True
    """Render the likely target's local views (candidates that see it, close-ups) in one worker thread
    while the global (or fallback) round is still in flight, once the answers so far make one id the
    leader by ``prepare_lead`` votes; the local stage then takes them at once when that id is the target,
    and renders again when it is not (the guess is discarded). The result is the same either way; only
    realm's time on the critical path drops (False: every stage renders after the round it follows)."""
    prepare_lead: int = 2
    """Votes the leader must be ahead of the runner-up (among the answers so far) before its local views
    are rendered speculatively (``prepare_next``); a larger lead guesses later and wrongly less often (a
    wrong guess still occupies the preparation thread until it finishes)."""
    call_timeout_s: float = 60.0
    """An MLLM call that runs longer than this many seconds is dropped (its view counts as not grounded)."""
    round_deadline_s: float = 180.0
    """Seconds after a round started when every reply still outstanding is dropped."""
    seed: int = 0
    """Seed of every random choice (K-means init, random views, close-up jitter)."""
