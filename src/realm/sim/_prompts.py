"""Queries for each object: explicit ("the red mug") and implicit (by function, "what would I drink my
coffee from?"). Implicit queries identify their object uniquely among the scene's objects: a category
present once is asked about by function alone; look-alikes (several objects of one category) by
function plus colour, and by function plus the nearest uniquely named other object when that picks
exactly one of them ("the cup for hot drinks closest to the book").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from realm.sim._catalog import CATEGORIES


@dataclass(frozen=True)
class Knowledge:
    """What an object of a category is for."""

    questions: tuple[str, ...]
    """implicit queries naming the category by its use only"""
    descriptor: str
    """a functional noun phrase ("cup for hot drinks") combined with colour or position for look-alikes"""


KNOWLEDGE: dict[str, Knowledge] = {
    "mug": Knowledge(
        ("what would I drink my morning coffee from?", "something to hold a hot cup of tea"),
        "cup for hot drinks",
    ),
    "soda_can": Knowledge(
        ("what fizzy drink could I open?", "something sweet and carbonated to drink"), "fizzy drink"
    ),
    "water_bottle": Knowledge(
        ("what could I carry water in on a hike?", "what should I refill to stay hydrated?"),
        "container for carrying water",
    ),
    "bowl": Knowledge(
        ("what would I eat my cereal or soup from?", "where could I serve a salad?"), "dish for soup"
    ),
    "ball": Knowledge(
        ("what could I throw and catch with a friend?", "something a dog would chase"),
        "toy to throw and catch",
    ),
    "book": Knowledge(("what could I read before bed?", "something with pages and a story"), "thing to read"),
    "teddy_bear": Knowledge(
        ("what soft toy would a child cuddle at night?", "something stuffed and furry to hug"), "cuddly toy"
    ),
    "desk_lamp": Knowledge(
        ("what should I switch on to read at night?", "what lights up my desk?"), "electric light"
    ),
    "potted_plant": Knowledge(
        ("what needs watering to stay alive?", "what living thing makes the room greener?"),
        "thing that needs watering",
    ),
    "gift_box": Knowledge(
        ("what present could I unwrap?", "what would I give someone on their birthday?"), "wrapped present"
    ),
    "party_hat": Knowledge(
        ("what would I wear on my head at a birthday party?", "a pointy thing for a celebration"),
        "thing worn at a party",
    ),
    "die": Knowledge(
        ("what do I roll when playing a board game?", "what decides how many squares I move?"),
        "thing rolled in board games",
    ),
    "apple": Knowledge(
        ("what healthy snack could I bite into?", "a fruit that keeps the doctor away"), "fruit to eat"
    ),
    "candle": Knowledge(
        (
            "what has a wick I could light for a cosy evening?",
            "what could make the room smell nice when lit?",
        ),
        "thing with a wick",
    ),
    "battery": Knowledge(
        (
            "what small thing stores electricity for a torch?",
            "what power cell could I swap when a toy stops working?",
        ),
        "power cell",
    ),
    "remote_control": Knowledge(
        ("what do I use to change the TV channel?", "what do I point at the television?"),
        "thing that changes TV channels",
    ),
    "alarm_clock": Knowledge(
        ("what tells me what time it is?", "what would wake me up in the morning?"),
        "thing that tells the time",
    ),
}


@dataclass(frozen=True)
class ObjectFacts:
    """What the prompt writer knows of one queryable object."""

    name: str
    category: str
    color: str
    center: np.ndarray  # (3,) metres
    support: str  # "table" | "floor"


def make_prompts(objects: list[ObjectFacts]) -> dict[str, dict[str, list[str]]]:
    """object name -> {"explicit": [...], "implicit": [...]} for every object (see the module notes)."""
    by_cat: dict[str, list[ObjectFacts]] = {}
    for o in objects:
        by_cat.setdefault(o.category, []).append(o)
    unique_refs = [o for o in objects if len(by_cat[o.category]) == 1]
    out: dict[str, dict[str, list[str]]] = {}
    for o in objects:
        cat = CATEGORIES[o.category]
        know = KNOWLEDGE[o.category]
        explicit = [cat.explicit.format(color=o.color, noun=cat.noun)]
        group = by_cat[o.category]
        same_support = [g for g in group if g.support == o.support]
        if o.support == "floor" and len(same_support) == 1:
            explicit.append(f"the {cat.noun} on the floor")
        if len(group) == 1:
            implicit = list(know.questions)
        else:
            implicit = [f"the {o.color} {know.descriptor}"]
            refs = [r for r in unique_refs if r.support == o.support]
            if refs:
                ref = min(refs, key=lambda r: float(np.linalg.norm(r.center[:2] - o.center[:2])))
                closest = min(group, key=lambda g: float(np.linalg.norm(ref.center[:2] - g.center[:2])))
                if closest.name == o.name:
                    implicit.append(f"the {know.descriptor} closest to the {CATEGORIES[ref.category].noun}")
        out[o.name] = {"explicit": explicit, "implicit": implicit}
    seen: dict[str, str] = {}
    for name, p in out.items():
        for q in p["explicit"] + p["implicit"]:
            assert q not in seen, f"query {q!r} names both {seen[q]} and {name}"
            seen[q] = name
    return out


# ------------------------------------------------------------------------------------ set queries

SET_QUERIES_FORMAT = 1
"""``format_version`` of ``queries.json``."""
SET_QUERY_TYPES = ("category", "lookalike", "pair", "absent")
"""Kinds of set query: every instance of a category, one look-alike pair, "the X and the Y", an object
that is not in the scene."""


def plural(noun: str) -> str:
    """English plural of a catalogue noun ("mug" -> "mugs", "gift box" -> "gift boxes", "die" -> "dice")."""
    head, _, last = noun.rpartition(" ")
    irregular = {"die": "dice"}
    if last in irregular:
        word = irregular[last]
    elif last.endswith(("s", "x", "ch", "sh")):
        word = last + "es"
    elif last.endswith("y") and last[-2:-1] not in "aeiou":
        word = last[:-1] + "ies"
    else:
        word = last + "s"
    return f"{head} {word}" if head else word


def make_set_queries(
    objects: list[ObjectFacts], prompts: dict[str, dict[str, list[str]]]
) -> list[dict[str, object]]:
    """Queries about zero, one or several objects, each ``{"text", "kind", "type", "targets", "category"}``.

    ``targets``: the object names the query means (sorted; ``[]`` for an absent object). Types
    (:data:`SET_QUERY_TYPES`): "category" -- "all the mugs" for every category in the scene (one target
    when the category is there once); "lookalike" -- "the red mug and the blue mug" for each pair of one
    category; "pair" -- "the red mug and the green book" for each object and its nearest object of
    another category (on the same support when there is one), each unordered pair once; "absent" --
    "the candle" (explicit) and a question by function (implicit) for every catalogue category not in
    the scene. ``prompts`` (:func:`make_prompts`) gives each object's explicit text; no set-query text is
    also a single-object prompt.
    """
    by_cat: dict[str, list[ObjectFacts]] = {}
    for o in objects:
        by_cat.setdefault(o.category, []).append(o)
    out: list[dict[str, object]] = []

    def add(text: str, kind: str, typ: str, targets: list[str], category: str = "") -> None:
        out.append(
            {"text": text, "kind": kind, "type": typ, "targets": sorted(targets), "category": category}
        )

    for cat in sorted(by_cat):
        group = sorted(by_cat[cat], key=lambda o: o.name)
        add(f"all the {plural(CATEGORIES[cat].noun)}", "explicit", "category", [o.name for o in group], cat)
        for i, a in enumerate(group):
            for b in group[i + 1 :]:
                text = f"{prompts[a.name]['explicit'][0]} and {prompts[b.name]['explicit'][0]}"
                add(text, "explicit", "lookalike", [a.name, b.name], cat)
    seen: set[frozenset[str]] = set()
    for o in sorted(objects, key=lambda o: o.name):
        others = [r for r in objects if r.category != o.category]
        near = [r for r in others if r.support == o.support] or others
        if not near:
            continue
        r = min(near, key=lambda r: (float(np.linalg.norm(r.center[:2] - o.center[:2])), r.name))
        if frozenset((o.name, r.name)) in seen:
            continue
        seen.add(frozenset((o.name, r.name)))
        add(
            f"{prompts[o.name]['explicit'][0]} and {prompts[r.name]['explicit'][0]}",
            "explicit",
            "pair",
            [o.name, r.name],
        )
    for cat in sorted(set(CATEGORIES) - set(by_cat)):
        add(f"the {CATEGORIES[cat].noun}", "explicit", "absent", [], cat)
        add(KNOWLEDGE[cat].questions[0], "implicit", "absent", [], cat)
    singles = {" ".join(q.lower().split()) for p in prompts.values() for qs in p.values() for q in qs}
    texts = [" ".join(str(q["text"]).lower().split()) for q in out]
    assert len(set(texts)) == len(texts) and not singles & set(texts), "a set query repeats another query"
    return out


def set_queries_json(queries: list[dict[str, object]]) -> dict[str, object]:
    """The content of ``queries.json``: ``{"format_version": 1, "queries": [...]}``."""
    return {"format_version": SET_QUERIES_FORMAT, "queries": queries}
