"""The ``dpges`` command.

Each sub-command is a config dataclass (its docstrings are the help text) plus a function
``run(cfg) -> int``.  Modules are imported only when their command runs, so ``dpges --help``
stays fast (torch takes seconds to import).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import inspect
import sys

from dpges.configs import OptionError, add_dataclass_arguments, dataclass_from_args, validate_config

#: command -> (module, config class, run function, one-line summary)
COMMANDS: dict[str, tuple[str, str, str, str]] = {
    "demo": ("dpges.cli.demo", "DemoConfig", "run_demo",
             "the main job: build the built-in scene and run the pipeline on it"),
    "synth": ("dpges.data.synth", "SynthConfig", "run_synth",
              "generate the built-in procedural scene (NeRF-Synthetic layout)"),
    "colmap": ("dpges.data.sfm", "ColmapConfig", "run_colmap",
               "structure-from-motion on a folder of photos (pycolmap) -> COLMAP scene"),
    "train": ("dpges.train.pipeline", "TrainConfig", "run_train", "train a DP-GES model (stages A, B, C)"),
    "eval": ("dpges.eval.evaluate", "EvalConfig", "run_eval", "evaluate a trained model on its test views"),
    "render": ("dpges.render.offline", "RenderConfig", "run_render", "render a model to images or a video"),
    "view": ("dpges.render.view", "ViewConfig", "run_view", "open the real-time OpenGL viewer on a model"),
    "serve": ("dpges.web.serve", "ServeConfig", "run_serve", "serve the WebGL2 browser viewer for a model"),
    "export-web": ("dpges.web.export", "ExportWebConfig", "run_export_web",
                   "write a static browser-viewer site for a model (compact web format)"),
    "mesh": ("dpges.render.mesh", "MeshConfig", "run_mesh",
             "extract a triangle mesh from a trained model (TSDF fusion of the surfel depth, Open3D)"),
    "bench": ("dpges.cli.bench", "BenchConfig", "run_bench",
              "run a benchmark (quality, popping, report, fps, kernels, geometry)"),
    "fetch-weights": ("dpges.eval.lpips_weights", "FetchWeightsConfig", "run_fetch_weights",
                      "fetch LPIPS backbone weights (AlexNet, VGG16) into the cache"),
}


def _load(name: str, which: str | None = None):
    """(config class, run function) of a command (``which``: the benchmark of ``dpges bench``)."""
    if name == "bench" and which is not None:
        from dpges.cli.bench import BENCH_COMMANDS

        module, cfg_name, fn_name, _ = BENCH_COMMANDS[which]
    else:
        module, cfg_name, fn_name, _ = COMMANDS[name]
    mod = importlib.import_module(module)
    return getattr(mod, cfg_name), getattr(mod, fn_name)


def _add_bench(sub, only_which: str | None) -> None:
    """``dpges bench WHICH ...``: one sub-parser per benchmark, each with its own config's options."""
    from dpges.cli.bench import BENCH_COMMANDS, BenchConfig

    p = sub.add_parser("bench", help=COMMANDS["bench"][3], description=inspect.cleandoc(BenchConfig.__doc__),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    bsub = p.add_subparsers(dest="which", metavar="WHICH", parser_class=_Parser)
    for which, (_, _, _, summary) in BENCH_COMMANDS.items():
        if only_which in (which, "*"):
            cfg_cls, _ = _load("bench", which)
            q = bsub.add_parser(which, help=summary, description=inspect.cleandoc(cfg_cls.__doc__ or summary),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
            add_dataclass_arguments(q, cfg_cls, skip=("which",))
        else:
            bsub.add_parser(which, help=summary, add_help=False)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors: ``dpges train: error: argument --mode: invalid
    choice ... (see dpges train --help)`` instead of the usage block, exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(only: str | None = None, which: str | None = None) -> argparse.ArgumentParser:
    """The top-level parser; sub-command configs are imported only for ``only`` (or all with "*")
    and, for ``dpges bench``, the benchmark ``which``."""
    parser = _Parser(
        prog="dpges",
        description="DP-GES: depth-peeled Gaussian-enhanced surfels. Train, evaluate and render.",
    )
    from dpges import __version__

    parser.add_argument("--version", action="version", version=f"dpges {__version__}")
    parser.add_argument("--debug", action="store_true",
                        help="show the Python traceback of an error (also: DPGES_DEBUG=1; before or after the command)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, _, _, summary) in COMMANDS.items():
        if name == "bench" and only in (name, "*"):
            _add_bench(sub, "*" if only == "*" else which)
        elif only in (name, "*"):
            cfg_cls, _ = _load(name)
            p = sub.add_parser(name, help=summary, description=inspect.cleandoc(cfg_cls.__doc__ or summary),
                               formatter_class=argparse.RawDescriptionHelpFormatter)
            add_dataclass_arguments(p, cfg_cls)
        else:
            sub.add_parser(name, help=summary, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    from dpges.cli import errors

    argv = list(sys.argv[1:] if argv is None else argv)
    debug = errors.debug_enabled()
    if "--debug" in argv[: argv.index("--") if "--" in argv else len(argv)]:
        argv.remove("--debug")  # accepted before or after the command
        debug = True
    command = next((a for a in argv if not a.startswith("-")), None)
    if command not in COMMANDS:
        command = None
    passthrough: list[str] = []
    if "--" in argv:  # everything after `--` goes to the command's `args` field (dpges bench)
        i = argv.index("--")
        argv, passthrough = argv[:i], argv[i + 1:]
    which = None
    if command == "bench":
        rest = [a for a in argv[argv.index("bench") + 1:] if not a.startswith("-")]
        from dpges.cli.bench import BENCH_COMMANDS

        which = rest[0] if rest and rest[0] in BENCH_COMMANDS else None
    parser = build_parser(only=command, which=which)
    ns = parser.parse_args(argv)
    if passthrough:
        ns.args = tuple(passthrough)
    if ns.command is None:
        parser.print_help()
        return 0
    if ns.command == "bench" and getattr(ns, "which", None) is None:
        build_parser(only="bench").parse_args(["bench", "--help"])
        return 0
    if passthrough and "args" not in {f.name for f in dataclasses.fields(_load(ns.command, getattr(ns, "which", None))[0])}:
        what = f"{ns.command} {ns.which}" if ns.command == "bench" else ns.command
        print(f"dpges {what}: error: arguments after `--` ({' '.join(passthrough)}) are not taken by this command; "
              f"give them as options (see dpges {what} --help)", file=sys.stderr)
        return 2
    errors.install_sigterm()
    label = f"{ns.command} {ns.which}" if ns.command == "bench" else ns.command  # "dpges bench quality: error: ..."
    try:
        cfg_cls, run = _load(ns.command, getattr(ns, "which", None))
        cfg = dataclass_from_args(cfg_cls, ns)
        validate_config(cfg)
    except OptionError as exc:  # a usage error, like argparse's own: exit 2 before any work
        if debug:
            raise
        print(f"dpges {label}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        print("dpges: interrupted", file=sys.stderr)
        return errors.exit_code(exc)
    try:
        return int(run(cfg) or 0)
    except KeyboardInterrupt as exc:
        print(f"dpges {label}: {'terminated' if isinstance(exc, errors.Terminated) else 'interrupted'}",
              file=sys.stderr)
        return errors.exit_code(exc)
    except Exception as exc:
        if debug:
            raise
        if errors.is_expected(exc):
            print(f"dpges {label}: error: {errors.describe(exc)}", file=sys.stderr)
        else:
            print(f"dpges {label}: internal error ({type(exc).__name__}: {errors.describe(exc)}); "
                  "rerun with --debug for the traceback and please report it", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
