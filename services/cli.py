"""The `slipgrip` console script: one entry point, sub-commands dispatched lazily.

Each sub-command lives in the module that owns it and exposes
``main(argv: list[str]) -> int``; importing it only when it is asked for keeps
``slipgrip --help`` fast and lets a user without, say, foxglove-sdk still record.
"""

from __future__ import annotations

import importlib
import sys

# sub-command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("services.runner", "run one service in the foreground"),
    "up": ("services.launcher", "run the services of compose.yaml as local processes"),
    "demo": ("services.sim.scenario", "the demo scenario on the simulated rig"),
    "scenario": ("services.sim.scenario", "run a scenario (NAME or FILE.toml)"),
    "calibrate": ("services.sim.calibrate", "compliance calibration of the finger"),
    "record": ("services.recorder.__main__", "record the rig's keys to MCAP"),
    "replay": ("services.recorder.replay", "publish a recording on its keys"),
    "estimate": ("services.estimator.offline", "run the estimator over a recording, offline"),
    "analyze": ("services.analyze", "analyse one contact image, print one JSON line"),
    "plot": ("services.recorder.plot", "the paper-style figure from a recording"),
    "export": ("services.recorder.export", "export a recording (--foxglove)"),
    "view": ("services.recorder.view", "live Foxglove WebSocket server on 127.0.0.1:8765"),
    "status": ("services.status", "the live services of a rig and their status"),
}


def _usage() -> str:
    width = max(len(name) for name in COMMANDS)
    lines = ["usage: slipgrip COMMAND [args]", "", "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    lines += ["", "`slipgrip COMMAND --help` for the flags of one command."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``slipgrip COMMAND ...``; returns the process exit code."""
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"slipgrip: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    if name == "demo":
        rest = ["demo", *rest]
    code: int = module.main(rest)
    return code


if __name__ == "__main__":
    sys.exit(main())
