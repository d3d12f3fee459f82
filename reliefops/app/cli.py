"""The ``reliefops`` command line: ``demo``, ``render SCENE.toml``, ``dataset SPEC.toml`` and
``info FILE``.

Every command takes ``--device`` (``cpu``, ``cuda``, ``cuda:1`` ...), ``--threads`` (torch
CPU threads), ``--memory-budget`` (``4GiB``, ``50%``, ``off``: see :mod:`reliefops.budget`)
and ``--debug``.

Exit status (docs/errors.md):

* 0: done.
* 2: an error the user can fix (a missing file, a bad scene key, an unreadable image, an
  output folder that is a file, a request past the memory budget): one line on stderr,
  ``reliefops: error: ...`` naming the file and key (a bad dataset spec: one such line per
  problem, all of them); no traceback.  Nothing has been written.
* 1: an internal error (a bug): one line, ``reliefops: internal error: ...``, and the hint
  to rerun with ``--debug``, which prints the traceback as well.
* 130: interrupted (Ctrl-C); 143: terminated (SIGTERM).  Temporary files are removed.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import traceback

import torch

from reliefops import __version__
from reliefops import budget as _budget
from reliefops._validation import ReliefTypeError, ReliefValueError
from reliefops.app import _output
from reliefops.app.dataset import parse_dataset, run_dataset
from reliefops.app.demo import run_demo
from reliefops.app.scene import SceneError, load_scene, parse_scene, render_scene
from reliefops.io import ReliefIOError, describe

__all__ = ["main", "build_parser"]

EXIT_USAGE = 2
EXIT_INTERNAL = 1
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143

# The errors a user can fix: printed as one line, exit status 2.
USER_ERRORS = (SceneError, ReliefIOError, ReliefValueError, ReliefTypeError, ValueError,
               MemoryError)


def _common(top: bool) -> argparse.ArgumentParser:
    # The options are accepted before and after the command; a subcommand's parser must not
    # overwrite a value given before the command with its own default, hence SUPPRESS there.
    common = argparse.ArgumentParser(add_help=False)
    group = common.add_argument_group("execution")
    group.add_argument("--device", default="cpu" if top else argparse.SUPPRESS,
                       help="torch device to render on: cpu (default), cuda, cuda:1, ...")
    group.add_argument("--threads", type=int, default=None if top else argparse.SUPPRESS,
                       metavar="N", help="torch CPU threads (default: torch's choice)")
    group.add_argument("--memory-budget", default=None if top else argparse.SUPPRESS,
                       metavar="SIZE",
                       help="refuse requests estimated to need more memory: bytes (4GiB, "
                            "500MB), a percentage of the available memory (50%%) or off "
                            f"(default: ${_budget.ENV_VAR}, else "
                            f"{round(_budget.DEFAULT_FRACTION * 100)}%% of the available memory)")
    group.add_argument("--debug", action="store_true",
                       default=False if top else argparse.SUPPRESS,
                       help="print the traceback of an error")
    return common


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for the docs and the tests)."""
    common = _common(top=False)
    parser = argparse.ArgumentParser(
        prog="reliefops", parents=[_common(top=True)],
        description="Relief texture mapping (Oliveira 2000, Fujita-Kanai 2003) from the "
                    "command line: render the built-in demo, render a TOML scene file, or "
                    "describe an image file.",
        epilog="Run 'reliefops COMMAND --help' for a command's options; the scene file "
               "format is documented in docs/scene-file.md.")
    parser.add_argument("--version", action="version", version=f"reliefops {__version__}",
                        help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    demo = sub.add_parser(
        "demo", parents=[common], help="render the built-in procedural scene to files",
        description="Render the built-in procedural relief texture and object from several "
                    "views with cube-map reflection mapping; writes PNG (over the "
                    "environment) and EXR (colour, A = mask, Z = camera depth) per view, "
                    "contact strips, the relief texture and the environment; prints the paths.")
    demo.add_argument("--out", default="reliefops_demo", metavar="DIR",
                      help="output folder (created; default: ./reliefops_demo)")
    demo.add_argument("--views", type=int, default=6, metavar="N",
                      help="views of the relief and of the object (default 6)")
    demo.add_argument("--size", type=int, default=256, metavar="PX",
                      help="square image size in pixels (default 256)")
    demo.add_argument("--no-object", action="store_true",
                      help="render the relief texture only")
    demo.add_argument("--quiet", action="store_true", help="no progress bar")

    render = sub.add_parser(
        "render", parents=[common], help="render a TOML scene file",
        description="Render a scene file: relief textures and objects from files, frames, "
                    "cameras (intrinsics + look-at, OpenCV extrinsics or orbits of N views), "
                    "lights, an environment, shading, method and output formats. The file "
                    "is validated before anything is rendered. Reference: "
                    "docs/scene-file.md.")
    render.add_argument("scene", metavar="SCENE.toml", help="the scene file")
    render.add_argument("--out", default=None, metavar="DIR",
                        help="output folder (default: [output] dir of the scene, else "
                             "<scene>_out beside it)")
    render.add_argument("--check", action="store_true",
                        help="only validate the scene file (and that its files exist)")
    render.add_argument("--quiet", action="store_true", help="no progress bar")

    dataset = sub.add_parser(
        "dataset", parents=[common], help="render a dataset of views from a TOML spec",
        description="Render a dataset: many textures (relief files, globs, a seeded "
                    "procedural generator) times seeded random or orbit views, written as "
                    "PNG / EXR / 16-bit depth PNG / .npz per view, with DIR/manifest.jsonl "
                    "(one line per finished view: camera K, R, t, frame, files) and "
                    "DIR/transforms.json (nerfstudio / instant-ngp). Reruns resume. "
                    "Reference: docs/dataset.md.")
    dataset.add_argument("spec", metavar="SPEC.toml", help="the dataset spec")
    dataset.add_argument("--out", default=None, metavar="DIR",
                         help="output folder (created; required unless --check)")
    dataset.add_argument("--workers", type=int, default=None, metavar="N",
                         help="rendering processes (default: the CPU count; 1: this process)")
    dataset.add_argument("--batch", type=int, default=8, metavar="B",
                         help="views per render call (default 8)")
    dataset.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                         help="render the shards as Ray tasks (optional dependency: pip "
                              "install 'reliefops[ray]'): a local Ray without ADDRESS, else "
                              "the cluster at ADDRESS (its workers must see DIR)")
    dataset.add_argument("--overwrite", action="store_true",
                         help="delete a previous run's files in DIR and start over (default: "
                              "resume, skipping the views already in the manifest)")
    dataset.add_argument("--check", action="store_true",
                         help="only validate the spec (and that its files exist)")
    dataset.add_argument("--quiet", action="store_true", help="no progress bar")

    info = sub.add_parser(
        "info", parents=[common], help="describe what an image file holds",
        description="Describe a relief texture, relief object, render, 16-bit depth PNG "
                    "(depth in scene units, by the scale stored in the file), cube map or "
                    "plain image file: size, channels, stored frame, value ranges.")
    info.add_argument("files", nargs="+", metavar="FILE", help="image file(s)")
    return parser


def _setup(args) -> None:
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be a positive integer, but got {args.threads}")
        torch.set_num_threads(args.threads)
    try:
        device = torch.device(args.device)
    except RuntimeError:
        raise ValueError(f"--device must be a torch device such as cpu or cuda, but got "
                         f"{args.device!r}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {args.device}: CUDA is not available in this torch build "
                         "(use --device cpu)")
    args.device = device
    if args.memory_budget is not None:
        _budget.parse_bytes(args.memory_budget, "--memory-budget")


def _cmd_demo(args) -> int:
    if args.views < 1 or args.size < 16:
        raise ValueError(f"--views must be >= 1 and --size >= 16, but got --views {args.views} "
                         f"--size {args.size}")
    out = _output.check_output_folder(args.out, "--out")
    paths = run_demo(out, views=args.views, size=args.size,
                     with_object=not args.no_object, progress=not args.quiet,
                     device=args.device)
    for path in paths:
        print(path)
    return 0


def _cmd_render(args) -> int:
    spec = parse_scene(args.scene)
    if args.out is not None:
        _output.check_output_folder(args.out, "--out")
    else:
        _output.check_output_folder(spec.output["dir"], f"{spec.path}: [output]: key 'dir'")
    if args.check:
        views = sum(c.pose.get("views", 1) for c in spec.cameras)
        print(f"{args.scene}: ok ({len(spec.reliefs)} relief(s), {len(spec.objects)} "
              f"object(s), {views} view(s))")
        return 0
    scene = load_scene(spec, device=args.device)
    for path in render_scene(scene, args.out, progress=not args.quiet, where="--out"):
        print(path)
    return 0


def _cmd_dataset(args) -> int:
    spec = parse_dataset(args.spec)
    if args.check:
        print(f"{args.spec}: ok ({len(spec.textures)} texture(s), {len(spec.samplers)} "
              f"view table(s), {len(spec.scene.cameras)} camera table(s))")
        return 0
    if args.out is None:
        raise ValueError("reliefops dataset: --out DIR is required (the output folder), but "
                         "got none (add --out DIR, or --check to validate only)")
    out = _output.check_output_folder(args.out, "--out")
    summary = run_dataset(spec, out, workers=args.workers, batch=args.batch,
                          overwrite=args.overwrite, progress=not args.quiet,
                          device=args.device, ray_address=args.ray)
    print(f"{summary.out}: {summary.total} view(s), {summary.rendered} rendered, "
          f"{summary.skipped} already done")
    return 0


def _cmd_info(args) -> int:
    texts = [describe(path) for path in args.files]
    print("\n\n".join(texts))
    return 0


@contextlib.contextmanager
def _memory_budget(value: str | None):
    """The command's budget: in the environment too, so that worker processes (the
    dataset's) inherit it."""
    if value is None:
        yield
        return
    before = os.environ.get(_budget.ENV_VAR)
    os.environ[_budget.ENV_VAR] = value
    try:
        with _budget.memory_budget(value):
            yield
    finally:
        if before is None:
            os.environ.pop(_budget.ENV_VAR, None)
        else:
            os.environ[_budget.ENV_VAR] = before


class _Terminated(BaseException):
    """SIGTERM, raised in the main thread so that writers delete their temporaries."""


def _on_sigterm(signum, frame):
    raise _Terminated


@contextlib.contextmanager
def _sigterm_cleans_up():
    try:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())  # one line, whatever the source


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 2 a user error, 1 an internal
    error; see the module docstring)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    debug = getattr(args, "debug", False)
    try:
        with _sigterm_cleans_up():
            _setup(args)
            with _memory_budget(args.memory_budget):
                return {"demo": _cmd_demo, "render": _cmd_render, "dataset": _cmd_dataset,
                        "info": _cmd_info}[args.command](args)
    except SceneError as err:  # a dataset spec's or scene file's every error, a line each
        if debug:
            traceback.print_exc()
        for line in err.errors:
            print(f"reliefops: error: {' '.join(line.split())}", file=sys.stderr)
        return EXIT_USAGE
    except USER_ERRORS as err:
        if debug:
            traceback.print_exc()
        message = _one_line(err)
        if isinstance(err, MemoryError):
            message = (f"out of memory ({message or 'the allocation failed'}); make the "
                       "request smaller or lower --memory-budget so it is refused earlier")
        print(f"reliefops: error: {message}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("reliefops: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except _Terminated:
        print("reliefops: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    except Exception as err:  # a bug: short by default, the traceback on request
        if debug:
            traceback.print_exc()
        print(f"reliefops: internal error: {type(err).__name__}: {_one_line(err)[:300]}"
              + ("" if debug else " (rerun with --debug for the traceback)"), file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
