"""The ``realm`` command. Each sub-command lives in its own module and is imported only when used,
so ``realm info`` never imports transformers or builds CUDA code."""

from __future__ import annotations

import importlib
import sys

from realm.errors import RealmError

# command -> (module, attribute). The attribute is either a function (run with tyro) or a dict of
# sub-command name -> function (for grouped commands such as ``realm field build``).
COMMANDS: dict[str, tuple[str, str, str]] = {
    "demo": ("realm.cli._demo", "demo", "build the synthetic scene, ground a query, edit it, write pictures"),
    "info": ("realm.cli._info", "info", "print what a scene path holds"),
    "render": ("realm.cli._render", "render_cmd", "render a view of a scene to PNG"),
    "train": ("realm.cli._train", "train", "train a 3D Gaussian Splatting scene from a capture"),
    "synth": ("realm.cli._synth", "synth", "write a procedural synthetic scene with ground truth"),
    "field": ("realm.cli._field", "COMMANDS", "identity field: build"),
    "lmseg": ("realm.cli._lmseg", "lmseg", "ground a query in one view (MLLM + SAM + id map)"),
    "query": ("realm.cli._query", "query", "ground a sentence to a refined 3D mask"),
    "eval": ("realm.cli._eval", "eval_cmd", "run and score every query of a dataset"),
    "bench": ("realm.cli._bench", "COMMANDS", "benchmark suites: accuracy"),
    "edit": ("realm.cli._edit", "COMMANDS", "edit the grounded object: remove, replace, style"),
    "view": ("realm.cli._view", "view", "interactive web viewer: ask, see, pick, edit, save"),
}


def _usage() -> str:
    lines = ["usage: realm COMMAND [options]   (realm COMMAND --help for details)", "", "commands:"]
    lines += [f"  {name:<8} {help_}" for name, (_, _, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    import tyro

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"realm: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module, attr, _ = COMMANDS[name]
    try:
        target = getattr(importlib.import_module(module), attr)
        prog = f"realm {name}"
        if isinstance(target, dict):
            if not rest or rest[0] in ("-h", "--help") or rest[0] not in target:
                subs = ", ".join(target)
                print(f"usage: {prog} {{{subs}}} [options]", file=sys.stderr if rest else sys.stdout)
                return 0 if not rest or rest[0] in ("-h", "--help") else 2
            target, prog, rest = target[rest[0]], f"{prog} {rest[0]}", rest[1:]
        result = tyro.cli(target, args=rest, prog=prog)
    except RealmError as e:
        from realm._util import escape_control

        line = " ".join(str(e).splitlines()) or type(e).__name__
        print(f"realm {name}: error: {escape_control(line)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return int(result) if isinstance(result, int) else 0


if __name__ == "__main__":
    raise SystemExit(main())
