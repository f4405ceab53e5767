"""``realm lmseg``: LMSeg on one view (render -> MLLM box -> SAM mask -> instance id)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import tyro

from realm._util import json_dumps


def lmseg(
    path: Annotated[Path, tyro.conf.Positional],
    query: Annotated[str, tyro.conf.Positional],
    /,
    *,
    field: Path,
    view: str = "0",
    mllm: str = "sim",
    model: str | None = None,
    sam: str | None = None,
    api_key_env: str = "OPENAI_API_KEY",
    out: Path = Path("lmseg.png"),
    max_side: int = 640,
    device: str = "auto",
    backend: str = "auto",
) -> int:
    """Ground QUERY in one rendered view of the scene at PATH; print the answer, write an overlay PNG.

    Args:
        path: scene path.
        query: the query, explicit or implicit.
        field: identity field folder.
        view: training camera index or name.
        mllm: 'sim[:p=..]' (simulated, synthetic scenes only), an OpenAI-compatible base URL, or 'qwen:DIR'.
        model: model name for an HTTP grounder.
        sam: 'sim' or a SAM/SAM2 model folder (default 'sim' with a simulated grounder).
        api_key_env: environment variable holding the API key (never printed).
        out: overlay picture (box, mask, id).
        max_side: the view is rendered with its longer side at most this many pixels.
    """

    from rich.console import Console

    from realm._io import write_png
    from realm.agent._config import QueryConfig
    from realm.agent._lmseg import lmseg as run_lmseg
    from realm.agent._output import draw_box, overlay
    from realm.cli._query import open_agent
    from realm.errors import ConfigError

    cfg = QueryConfig(render_max_side=max_side)
    s = open_agent(Console(stderr=True), path, field, mllm, sam, model, api_key_env, cfg, device, backend)
    cams = s.engine.cameras
    names = list(cams.names)
    if view in names:
        i = names.index(view)
    elif view.isdigit() and int(view) < len(names):
        i = int(view)
    else:
        raise ConfigError(f"--view {view!r}: not a camera index (0..{len(names) - 1}) or name")
    rv = s.engine.render_views(cams[[i]], [i])
    context = s.engine.view_contexts(rv)[0]
    r = run_lmseg(names[i], rv.images[0], rv.id_maps[0], query, s.grounder, s.segmenter, context=context)
    print(json_dumps(r.summary(), indent=2))
    pic = rv.images[0]
    if r.mask is not None:
        pic = overlay(pic, r.mask)
    if r.grounding.box_xyxy is not None:
        pic = draw_box(pic, r.grounding.box_xyxy, f"id {r.target_id}: {r.grounding.label}")
    write_png(out, pic)
    print(f"wrote {out}")
    return 0
