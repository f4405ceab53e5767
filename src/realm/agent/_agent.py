"""``realm.Agent``: a scene, its identity field and the 2D models, bound once; ``.query(sentence)``."""

from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path
from typing import cast

from realm._util import resolve_device
from realm.agent._config import QueryConfig
from realm.agent._oracle import GroundTruthSource
from realm.agent._query import QueryEngine, QueryResult
from realm.agent._route import Route, choose_route, run_concept_query
from realm.agent._set_query import run_set_query
from realm.agent._sets import TARGET_MODES, SetConfig, TargetMode, wants_many
from realm.errors import ConfigError
from realm.field import IdentityField
from realm.models import (
    BoxSegmenter,
    ConceptGrounder,
    ConceptSegmenter,
    Grounder,
    QueryAccounting,
    is_simulated,
    model_choices,
    scene_ground_truth,
)
from realm.scene import Cameras, GaussianScene, LoadedScene


class Agent:
    """The REALM agent on one scene: ``Agent(scene, field, grounder=..., segmenter=...).query(sentence)``.

    Args:
        scene: a scene path, or what :func:`realm.load_scene` returned (its training cameras are used:
            ``split.json`` when the folder has one).
        field: an identity field folder (``realm field build`` / :func:`realm.build_field`) or a loaded
            :class:`IdentityField`.
        grounder: a model spec (``http(s)://HOST[:PORT][/PATH][#MODEL]``, ``'qwen:DIR'``, ``'qwen3:DIR'``,
            or a kind a plugin registered, e.g. the simulated ``'sim[:p=..,seed=..]'``; see
            :mod:`realm.models._spec`) or a grounder object. Required.
        segmenter: a spec (``'sam:DIR'``, ``'sam3:DIR'``, a SAM folder, or a plugin's kind such as
            ``'sim[:..]'`` or ``'sim-concept[:..]'``) or a segmenter object. Required. One that answers
            concept prompts (``sam3:DIR``, ``sim-concept``) also answers explicit noun phrases without the
            MLLM (``route``).
        cfg: the default :class:`QueryConfig` (a query's own ``cfg=`` applies to it alone).
        sets: the default set rule of multi-target queries (``query(..., targets="many")``).
        ground_truth: the ground-truth id maps simulated models read (evaluation only). None: from the
            registered ground-truth provider when a model is simulated.
        model, api_key_env: model name and API-key variable of an HTTP grounder.
        device, backend: torch device and renderer backend.
        route: the default query route, "auto", "concept" or "mllm" (:mod:`realm.agent._route`).

    SIMULATED models (``'sim'``) are evaluation tools that read ground truth (a plugin above the core);
    real models never see it.
    """

    def __init__(
        self,
        scene: str | Path | LoadedScene,
        field: str | Path | IdentityField,
        *,
        grounder: str | Grounder | None = None,
        segmenter: str | BoxSegmenter | None = None,
        cfg: QueryConfig = QueryConfig(),
        sets: SetConfig = SetConfig(),
        ground_truth: GroundTruthSource | None = None,
        model: str | None = None,
        api_key_env: str = "OPENAI_API_KEY",
        device: str = "auto",
        backend: str = "auto",
        route: Route = "auto",
    ):
        from realm.field import split_cameras
        from realm.models import build_grounder, build_segmenter

        if grounder is None or segmenter is None:
            raise _missing_models(grounder, segmenter)
        loaded = _loaded(scene)
        if loaded.gaussians is None:
            raise ConfigError(f"{loaded.root}: no 3DGS PLY found; queries need a trained 3DGS scene")
        dev = resolve_device(device)
        gaussians = loaded.gaussians.to(dev)
        if not isinstance(field, IdentityField):
            source = field
            field = IdentityField.load(field, device=dev)
            field.check_scene(gaussians, source=source)
        self.root = Path(loaded.root)
        """The scene folder."""
        train, self.test_cameras = split_cameras(loaded.cameras, self.root)
        self.grounder: Grounder = (
            build_grounder(grounder, model=model, api_key_env=api_key_env, scene_root=self.root)
            if isinstance(grounder, str)
            else grounder
        )
        self.segmenter: BoxSegmenter = (
            build_segmenter(segmenter, device=str(dev), scene_root=self.root)
            if isinstance(segmenter, str)
            else segmenter
        )
        self.simulated = is_simulated(self.grounder) or is_simulated(self.segmenter)
        """True when a 2D model is SIMULATED (an evaluation tool reading ground truth)."""
        if self.simulated and ground_truth is None:
            ground_truth = scene_ground_truth(self.root, gaussians, backend=backend)
        self.route: Route = route
        """The default query route ("auto": the rule of realm.agent._route; "concept"; "mllm")."""
        self.sets = sets
        """The default set rule of multi-target queries."""
        self.engine = QueryEngine(
            gaussians, field, train, cfg=cfg, backend=backend, ground_truth=ground_truth
        )
        """The query engine (caches the candidate views of every configuration asked)."""

    @property
    def scene(self) -> GaussianScene:
        """The 3DGS scene (on the agent's device)."""
        return self.engine.scene

    @property
    def cameras(self) -> Cameras:
        """The training cameras the agent renders and picks views from."""
        return self.engine.cameras

    @property
    def field(self) -> IdentityField:
        """The identity field."""
        return self.engine.field

    def prepare(self, cfg: QueryConfig | None = None) -> None:
        """Render once, for this field, every training view a query can ask (:meth:`QueryEngine.prepare`:
        the candidate views at both scales), so that later queries render at most their close-ups."""
        self.engine.prepare(cfg)

    def query(
        self,
        sentence: str,
        *,
        cfg: QueryConfig | None = None,
        on_stage: Callable[[str], None] | None = None,
        targets: TargetMode = "one",
        sets: SetConfig | None = None,
        route: Route | None = None,
    ) -> QueryResult:
        """Ground ``sentence`` in the scene; ``cfg`` (default: the agent's) applies to this query only.

        ``targets``: "one" (default: the single-object REALM path), "many" (set voting over views,
        zero or more targets, "not found" an answer: a :class:`~realm.agent._set_query.SetQueryResult`), or
        "auto" ("many" when the sentence asks for several objects, :func:`~realm.agent._sets.wants_many`).
        ``sets``: the set rule (default: the agent's ``sets``). ``route``: "auto" (explicit noun phrases to
        the concept segmenter when the segmenter answers concept prompts, the rest to the MLLM:
        :mod:`realm.agent._route`), "concept" or "mllm" (default: the agent's ``route``); the result's
        ``route`` says which path answered."""
        if targets not in TARGET_MODES:
            raise ConfigError(f"targets={targets!r}: expected one of {', '.join(TARGET_MODES)}")
        many = targets == "many" or (targets == "auto" and wants_many(sentence))
        path, why = choose_route(sentence, route or self.route, self.segmenter, many=many)
        if path == "concept":
            concept = cast(ConceptSegmenter, self.segmenter)
            if not many:
                return run_concept_query(
                    self.engine, sentence, concept, cfg=cfg, on_stage=on_stage, reason=why
                )
            # set voting over the phrase's instances, no MLLM; its calls are counted here
            acc = QueryAccounting()
            with acc.activate():
                result = self._query_with(
                    ConceptGrounder(concept), sentence, cfg=cfg, on_stage=on_stage, many=True, sets=sets
                )
            result.accounting = acc.summary()
        else:
            result = self._query_with(
                self.grounder, sentence, cfg=cfg, on_stage=on_stage, many=many, sets=sets
            )
        result.route, result.route_reason = path, why
        return result

    def _query_with(
        self,
        grounder: Grounder,
        sentence: str,
        *,
        cfg: QueryConfig | None,
        on_stage: Callable[[str], None] | None,
        many: bool,
        sets: SetConfig | None,
    ) -> QueryResult:
        """The grounder + box segmenter path (single-target REALM, or set voting when ``many``)."""
        if many:
            return run_set_query(
                self.engine,
                sentence,
                grounder,
                self.segmenter,
                cfg=cfg,
                sets=sets or self.sets,
                on_stage=on_stage,
            )
        return self.engine.run(sentence, grounder, self.segmenter, cfg=cfg, on_stage=on_stage)

    def with_models(
        self, *, grounder: Grounder | None = None, segmenter: BoxSegmenter | None = None
    ) -> Agent:
        """A copy that asks other model objects and shares this agent's engine (and its caches)."""
        other = copy.copy(self)
        other.grounder = grounder or self.grounder
        other.segmenter = segmenter or self.segmenter
        other.simulated = is_simulated(other.grounder) or is_simulated(other.segmenter)
        return other


def _missing_models(grounder: object, segmenter: object) -> ConfigError:
    """The one-line error naming the choices of the models not given."""
    missing = []
    if grounder is None:
        missing.append(f"grounder= ({model_choices('grounder')}, or a Grounder object)")
    if segmenter is None:
        missing.append(f"segmenter= ({model_choices('segmenter')}, or a BoxSegmenter object)")
    return ConfigError("realm.Agent needs its 2D models: pass " + " and ".join(missing))


def _loaded(scene: str | Path | LoadedScene) -> LoadedScene:
    if isinstance(scene, LoadedScene):
        return scene
    from realm.scene import load_scene

    return load_scene(scene)
