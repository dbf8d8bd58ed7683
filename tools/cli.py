"""The ``cell`` command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def _cmd_demo(args: argparse.Namespace) -> int:
    from tools.demo import run_servo_demo, run_tower_demo

    if args.which == "servo":
        return run_servo_demo(args.config)
    return run_tower_demo(args.config, viewer=args.viewer, keep_serving=args.keep_serving)


def _load_cell(path: str | None, command: str) -> Any:
    """The config at ``path`` (None: the built-in cell), checked that this build can put
    its parts together; None after printing the one-line problem as ``command``."""
    from cell.config import load_config
    from cell.core.errors import ConfigError
    from cell.runtime.build import check_buildable

    try:
        config = load_config(path)
    except ConfigError as err:
        print(f"{command}: {err.message}", file=sys.stderr)
        return None
    try:
        check_buildable(config)
    except ConfigError as err:
        print(f"{command}: {path or 'the built-in cell'}: {err.message}", file=sys.stderr)
        return None
    return config


def _cmd_serve(args: argparse.Namespace) -> int:
    from api.server import serve

    config = _load_cell(args.config, "cell serve")
    return 2 if config is None else serve(config)


def _cmd_config_check(args: argparse.Namespace) -> int:
    import json

    import yaml

    config = _load_cell(args.file, "cell config check")
    if config is None:
        return 2
    from cell.core.credentials import redact

    data = config.model_dump(mode="json")
    if data["api"]["token"] is not None:
        # unset in the output, so that it loads again with the token from where it came
        data["api"]["token"] = None
        print("cell config check: api.token is set (not shown)", file=sys.stderr)
    # every other secret (robot.rws.password, ...): masked, never printed
    data = redact(data)
    if args.format == "json":
        print(json.dumps(data, indent=2))
    else:
        print(
            yaml.safe_dump(data, sort_keys=False, allow_unicode=True, default_flow_style=None),
            end="",
        )
    return 0


def _cmd_config_schema(args: argparse.Namespace) -> int:
    import json

    from cell.config import config_schema

    print(json.dumps(config_schema(), indent=2))
    return 0


def _cmd_task_check(args: argparse.Namespace) -> int:
    import yaml

    from cell.core.errors import ConfigError
    from tasks.sequence import load_sequence, shown_steps

    try:
        seq, steps = load_sequence(args.file)
    except ConfigError as err:
        print(f"cell task check: {err.message}", file=sys.stderr)
        return 2
    params = {
        n: {"type": d.type, "default": d.default} if d.default is not None else {"type": d.type}
        for n, d in seq.params.items()
    }
    required = [n for n, d in seq.params.items() if d.default is None]
    out = {
        "name": seq.name,
        "summary": seq.summary,
        "params": params,
        "steps": shown_steps(seq, steps),
    }
    print(yaml.safe_dump(out, sort_keys=False, default_flow_style=None), end="")
    if required:
        print(f"# required at submission: {', '.join(required)}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    import os

    from tools import bench

    if args.minutes is not None:
        # only the soak has a length; elsewhere the flag would silently do nothing
        if args.name != "soak" or not args.minutes > 0:
            print("cell bench: --minutes M (M > 0) is for `cell bench soak` only", file=sys.stderr)
            return 2
        os.environ["CELL_BENCH_SOAK_MINUTES"] = str(args.minutes)
    quick = True if args.quick else (False if args.full else None)
    return bench.run(args.name, quick=quick, json_path=args.json)


def _cmd_scenes_generate(args: argparse.Namespace) -> int:
    from tools.scenes import scene_yaml

    text = scene_yaml(args.seed)
    if args.out is None:
        sys.stdout.write(text)
    else:
        Path(args.out).write_text(text, encoding="utf-8")
    return 0


def _cmd_sim_snapshot(args: argparse.Namespace) -> int:
    from cell.core.errors import ConfigError
    from tools.sim import snapshot

    try:
        paths = snapshot(args.scene, args.out, seed=args.seed)
    except ConfigError as exc:
        print(f"cell sim snapshot: {exc.message}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser for every ``cell`` sub-command."""
    from tools.bench import BENCHMARKS

    parser = argparse.ArgumentParser(
        prog="cell", description="Cell controller for uncalibrated 6-DOF visual servoing."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = sub.add_parser(
        "demo",
        help="on the simulated cell over the REST API: tower (default) stacks three dice; "
        "servo calibrates, teaches and servos back",
    )
    demo.add_argument(
        "which", nargs="?", choices=["tower", "servo"], default="tower", help="which demo"
    )
    demo.add_argument("--config", metavar="F", help="cell YAML file (default: built-in cell)")
    demo.add_argument("--viewer", action="store_true", help="spawn a Rerun viewer")
    demo.add_argument("--keep-serving", action="store_true", help="keep the API up after the demo")
    demo.set_defaults(func=_cmd_demo)

    serve = sub.add_parser("serve", help="run the REST API (uvicorn) for the cell")
    serve.add_argument("--config", metavar="F", help="cell YAML file (default: built-in cell)")
    serve.set_defaults(func=_cmd_serve)

    config = sub.add_parser("config", help="validate a cell YAML file, or print its schema")
    config_sub = config.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    check = config_sub.add_parser(
        "check",
        help="validate a file (with the CELL_* environment overrides) and print the "
        "resolved config, every default filled in; exit 2 on a problem",
    )
    check.add_argument("file", nargs="?", metavar="F", help="cell YAML file (default: built-in)")
    check.add_argument("--format", choices=["yaml", "json"], default="yaml")
    check.set_defaults(func=_cmd_config_check)
    schema = config_sub.add_parser("schema", help="print the config file's JSON schema")
    schema.set_defaults(func=_cmd_config_schema)

    task = sub.add_parser("task", help="users' own sequences of steps (YAML)")
    task_sub = task.add_subparsers(dest="task_command", required=True, metavar="ACTION")
    task_check = task_sub.add_parser(
        "check",
        help="validate a sequence file and print its resolved steps; exit 2 on a problem",
    )
    task_check.add_argument("file", metavar="F", help="sequence YAML file")
    task_check.set_defaults(func=_cmd_task_check)

    from tools import emulate, local

    local.add_commands(sub)
    emulate.add_commands(sub)

    from tools import camera_commands

    camera_commands.add_commands(sub)

    from tools.experiments.runner import add_command as add_experiments

    add_experiments(sub)

    bench = sub.add_parser(
        "bench",
        help="run the benchmarks and print their figures",
        description="With no name: every benchmark, each in its quick mode. A name (or "
        "all) runs at full length unless --quick is given.",
    )
    bench.add_argument(
        "name",
        nargs="?",
        choices=[*BENCHMARKS, "all"],
        help="which benchmark (default: every one, quick)",
    )
    mode = bench.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="the quick mode of each benchmark")
    mode.add_argument("--full", action="store_true", help="full length, also with no name")
    bench.add_argument(
        "--json",
        type=Path,
        default=None,
        metavar="FILE",
        help="write every figure and the machine as JSON",
    )
    bench.add_argument(
        "--minutes", type=float, metavar="M", help="soak: length of the measured part (30)"
    )
    bench.set_defaults(func=_cmd_bench)

    sim = sub.add_parser("sim", help="the simulated cell")
    sim_sub = sim.add_subparsers(dest="sim_command", required=True, metavar="SIM_COMMAND")
    snap = sim_sub.add_parser("snapshot", help="write one PNG per camera at the home pose")
    snap.add_argument("--scene", default=None, help="YAML scene file (default: built-in scene)")
    snap.add_argument("--out", required=True, help="directory for <camera>.png")
    snap.add_argument("--seed", type=int, default=0, help="random seed (camera noise)")
    snap.set_defaults(func=_cmd_sim_snapshot)

    scenes = sub.add_parser("scenes", help="random cells inside issue 24's envelope")
    scenes_sub = scenes.add_subparsers(dest="scenes_command", required=True, metavar="ACTION")
    gen = scenes_sub.add_parser("generate", help="print (or write) the cell config of one seed")
    gen.add_argument("--seed", type=int, required=True, help="the draw's seed")
    gen.add_argument("--out", default=None, help="write the YAML here (default: stdout)")
    gen.set_defaults(func=_cmd_scenes_generate)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``cell`` console script; returns the process exit code."""
    args = build_parser().parse_args(argv)
    code: int = args.func(args)
    return code


if __name__ == "__main__":
    sys.exit(main())
