"""``realm view PATH [--field FIELD] [--mllm SPEC]``: serve the interactive web viewer."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import tyro

from realm.agent._config import QueryConfig
from realm.view._render import RenderConfig


def view(
    path: Annotated[Path, tyro.conf.Positional],
    /,
    *,
    field: Path | None = None,
    mllm: str | None = None,
    model: str | None = None,
    sam: str | None = None,
    api_key_env: str = "OPENAI_API_KEY",
    port: int = 8080,
    host: str = "127.0.0.1",
    out: Path = Path("view_out"),
    render: RenderConfig = RenderConfig(),
    cfg: QueryConfig = QueryConfig(),
    device: str = "auto",
    backend: str = "auto",
) -> int:
    """Open the scene at PATH in a web viewer: render modes, training views, queries, click/box
    selection, previewed edits saved as a new PLY.

    Args:
        path: scene folder or 3DGS PLY.
        field: identity field folder (from `realm field build`): identity view, segment clicks, queries.
        mllm: grounder for queries: 'sim[:p=0.3,seed=0]' (simulated, synthetic scenes only), an
            OpenAI-compatible base URL, or 'qwen:DIR'; without it, picking and editing only.
        model: model name for an HTTP grounder.
        sam: segmenter: 'sim' or a SAM/SAM2 model folder (default: 'sim' with a simulated grounder).
        api_key_env: environment variable holding the API key (never printed).
        port: TCP port (0: any free port).
        host: interface to bind; 127.0.0.1 keeps the viewer on this machine.
        out: folder for saved edits and exported selections (never the scene folder).
        render: how frames are drawn.
        cfg: the query agent's options.
        device: torch device (auto, cpu, cuda).
        backend: render backend (auto, torch, gsplat).
    """
    try:
        import viser  # noqa: F401
    except ImportError:
        from realm.errors import ConfigError

        raise ConfigError("realm view needs viser: pip install 'realm[view]'") from None
    from realm.view import Viewer, ViewerConfig

    v = Viewer(
        path,
        field=field,
        mllm=mllm,
        model=model,
        sam=sam,
        api_key_env=api_key_env,
        cfg=ViewerConfig(host=host, port=port, out=out, render=render),
        query_cfg=cfg,
        device=device,
        backend=backend,
    )
    v.warm_up()
    print(f"realm view: serving {path} at {v.url} (Ctrl-C stops)", flush=True)
    try:
        while True:
            time.sleep(1.0)
    finally:
        v.close()
