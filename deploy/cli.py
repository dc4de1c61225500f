"""``fleetscan`` command line: argument parsing only; each subcommand lives in its own module.

Subcommands import their module lazily so that ``fleetscan --help`` stays fast
and a broken optional dependency of one command does not break the others.
"""

from __future__ import annotations

import os
import sys

# Idle OpenBLAS threads steal the second core from numba / ray casting (measured).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

_COMMANDS = {
    "scan": ("fleetscan.deploy.scan", "scan_main", "integrate depth frames from given (or orbit) poses, mesh, evaluate"),
    "eval": ("fleetscan.sims.evaluation", "eval_main", "evaluate a reconstructed mesh against a scene's ground truth"),
    "run": ("fleetscan.deploy.run", "run_main", "run a reconstruction mission (single / centralized / distributed)"),
    "agent": ("fleetscan.deploy.processes", "agent_main", "run one robot of a fleet over Zenoh (see deploy/BOARDS.md)"),
    "basestation": ("fleetscan.deploy.processes", "basestation_main", "run the base station of a centralized fleet"),
    "record": ("fleetscan.deploy.recording", "record_main", "record a Zenoh mission's traffic to an MCAP file"),
    "replay": ("fleetscan.deploy.recording", "replay_main", "summarise and check an MCAP mission recording"),
    "bench": ("fleetscan.deploy.bench", "bench_main", "benchmarks that print figures (perception, ...)"),
    "scenes": ("fleetscan.deploy.cli", "_scenes_main", "list the built-in scenes and their parameters"),
}


def _usage() -> str:
    lines = ["usage: fleetscan <command> [options]", "", "commands:"]
    lines += [f"  {name:<11} {help_}" for name, (_, _, help_) in _COMMANDS.items()]
    lines += ["", "fleetscan <command> --help for the options of a command"]
    return "\n".join(lines)


def _scenes_main(argv: list[str] | None = None) -> int:
    import json

    from fleetscan.sims.scenes import get_scene, list_scenes
    from fleetscan.common.config import as_dict

    for name in list_scenes():
        scene = get_scene(name)
        ext = (scene.structure.bounds[1] - scene.structure.bounds[0]).round(1).tolist()
        print(f"{name:<11} extent {ext} m, {len(scene.structure.faces)} triangles")
        print("            " + json.dumps(as_dict(scene.profile)) if hasattr(scene.profile, "__dataclass_fields__") else "")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in _COMMANDS:
        print(f"fleetscan: unknown command '{name}'\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, func_name, _ = _COMMANDS[name]
    import importlib

    from fleetscan.common.errors import FleetscanError

    func = getattr(importlib.import_module(module_name), func_name)
    try:
        return int(func(rest) or 0)
    except FleetscanError as exc:
        print(f"fleetscan {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fleetscan {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
