"""The `anytraj` command line. Every sub-command only wraps the Python API.

One module per command group, each adding its sub-commands with `add_parsers(sub)`:
data.py (tasks, collect, info, annotate, import-videos, viz tracks), train.py (train-tracks,
train-policy), evaluate.py (eval, eval-offline, eval-tracks, viz predict, viz attention), benchmark.py
(benchmark, cross-embodiment), bench.py (bench ...), serve.py (serve), interop.py (export-lerobot,
import-lerobot, import-libero); common.py holds the flags they share.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

from anytraj.cli import bench, benchmark, data, evaluate, interop, serve, train
from anytraj.cli.common import Parser


def _version() -> str:
    import anytraj

    return anytraj.__version__


def build_parser() -> Parser:
    parser = Parser(
        prog="anytraj",
        description="Any-point Trajectory Modeling: point tracks from videos -> track-guided robot policies.",
    )
    parser.add_argument("--version", action="version", version=f"anytraj {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    data.add_parsers(sub)
    interop.add_parsers(sub)
    train.add_parsers(sub)
    evaluate.add_parsers(sub)
    benchmark.add_parsers(sub)
    viz = sub.add_parser("viz", help="videos and figures").add_subparsers(dest="viz", required=True, metavar="VIZ")
    data.add_viz_parsers(viz)
    evaluate.add_viz_parsers(viz)
    bench.add_parsers(sub)
    serve.add_parsers(sub)
    return parser


def _terminate_as_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt  # `kill PID` stops like Ctrl-C: training keeps a resume point, workers end


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    args.argv = argv  # for the reports that record the command (see common.command_line)
    # A run started in the background (`nohup anytraj ... &`) ignores SIGINT, so SIGTERM is how it is stopped;
    # only where no one else handles it (an embedding program's handler is kept).
    own_sigterm = threading.current_thread() is threading.main_thread() and (
        signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    )
    if own_sigterm:
        signal.signal(signal.SIGTERM, _terminate_as_interrupt)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileExistsError, FileNotFoundError) as error:
        message = " ".join(str(error).split())  # one line, whatever the message holds
        print(f"anytraj {args.command}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted; run the same command again to resume", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `anytraj tasks | head`: the reader left; say nothing more
        sys.stderr.close()
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error when Python flushes
        return 141
    finally:
        if own_sigterm:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
