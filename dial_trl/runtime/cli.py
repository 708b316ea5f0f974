"""One entry point for the errors a person can act on: every recipe and tool runs its ``main`` through
:func:`run_cli`.

An expected failure — bad input (a missing, empty or foreign file, a value out of range), a full disk, a read-only
path, a failure the code already words as one line (``sys.exit("…")``), memory a size option asks for that the
machine does not have — ends with that one line on stderr and exit status 2; Ctrl-C before a training loop has
its own handler ends with status 130, and so does Ctrl-C in the first seconds, while the entry point still imports
torch (:func:`interrupt_quietly`, its first statement). The traceback is shown with ``--debug`` on the command line or
``DIAL_DEBUG=1`` in the environment. Anything else (a programming error) keeps its traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from typing import Any, NoReturn

#: Exit status of an expected failure (argparse's for bad usage) and of an interrupt (128 + SIGINT).
EXIT_ERROR = 2
EXIT_INTERRUPTED = 130


def debug_requested(argv: list[str] | None = None) -> bool:
    """``--debug`` among the arguments (removed from ``sys.argv``) or ``DIAL_DEBUG`` set to a true value."""
    argv = sys.argv if argv is None else argv
    flag = "--debug" in argv
    while "--debug" in argv:
        argv.remove("--debug")
    return flag or os.environ.get("DIAL_DEBUG", "").strip().lower() in ("1", "true", "yes")


def one_line(err: BaseException) -> str:
    """The error as one line: its message with whitespace folded, or its type when it has none."""
    text = " ".join(str(err).split())
    if isinstance(err, OSError) and err.filename is not None and str(err.filename) not in text:
        text = f"{text}: {err.filename}"
    return text or type(err).__name__


def out_of_memory(err: BaseException) -> bool:
    """Whether ``err`` is an allocation the machine could not serve: ``MemoryError``, CUDA's
    ``torch.OutOfMemoryError``, or the CPU allocator's ``RuntimeError`` ("can't allocate memory")."""
    if isinstance(err, MemoryError):
        return True
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(err, getattr(torch, "OutOfMemoryError", ())):
        return True
    return isinstance(err, RuntimeError) and "can't allocate memory" in str(err)


def memory_line(err: BaseException) -> str:
    """One line for :func:`out_of_memory` errors: how much was asked for, and what to reduce."""
    import re

    asked = re.search(r"allocate (\d+) bytes", str(err)) or re.search(r"allocate ([\d.]+ [KMGT]iB)", str(err))
    size = asked.group(1) if asked else ""
    if size.isdigit():
        size = f"{int(size) / 2**30:,.1f} GiB"
    what = f" ({size} asked for at once)" if size else ""
    return (
        f"out of memory{what}: a size option is larger than this machine holds; reduce the batch size "
        "(--optim.batch_size, --groups.group_size) or the model (--model.dim)"
    )


def interrupt_quietly(name: str) -> None:
    """Make Ctrl-C before :func:`run_cli` starts (an entry point importing torch and TorchRL, its first seconds) end
    as one in ``main`` does: ``[name] interrupted`` on stderr and status 130, not the import machinery's traceback.
    Call it as the entry point's first statement; ``--debug`` or ``DIAL_DEBUG=1`` keep the traceback. Nothing has
    been written by then, so nothing is left to clean up."""
    if "--debug" in sys.argv or os.environ.get("DIAL_DEBUG", "").strip().lower() in ("1", "true", "yes"):
        return
    previous = sys.excepthook

    def hook(kind: type[BaseException], value: BaseException, tb: Any) -> None:
        if not issubclass(kind, KeyboardInterrupt):
            return previous(kind, value, tb)
        print(f"[{name}] interrupted", file=sys.stderr)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(EXIT_INTERRUPTED)  # Python would re-raise SIGINT on itself; the status is run_cli's

    sys.excepthook = hook


def _one_line_error(parser: argparse.ArgumentParser, message: str) -> NoReturn:
    """``argparse``'s error, in one line: the usage block of a tool with many options ran to seven lines."""
    parser.exit(EXIT_ERROR, f"{parser.prog}: error: {message} (--help lists the options)\n")


def run_cli(main: Callable[[], Any], name: str) -> NoReturn:
    """Run ``main`` and exit: 0 on success (or ``main``'s own status), 2 with one line on an expected failure, 130
    on Ctrl-C (module doc)."""
    debug = debug_requested()
    from dial_trl.data import DatasetError
    from dial_trl.runtime.checkpoint import CheckpointError
    from dial_trl.runtime.config import ConfigError
    from dial_trl.runtime.run_dir import RunDirError

    expected = (DatasetError, CheckpointError, ConfigError, RunDirError, OSError, ValueError)
    previous = argparse.ArgumentParser.error
    argparse.ArgumentParser.error = _one_line_error  # a bad flag is one line too, not the whole usage block
    try:
        _run(main, name, debug, expected)
    finally:
        argparse.ArgumentParser.error = previous


def _run(main: Callable[[], Any], name: str, debug: bool, expected: tuple[type[BaseException], ...]) -> NoReturn:
    try:
        status = main()
    except SystemExit as done:
        if isinstance(done.code, str):  # a failure the code worded itself
            print(done.code, file=sys.stderr)
            sys.exit(EXIT_ERROR)
        raise
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"[{name}] interrupted", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    except expected as err:
        if debug:
            raise
        print(f"[{name}] error: {one_line(err)} (the traceback: --debug or DIAL_DEBUG=1)", file=sys.stderr)
        sys.exit(EXIT_ERROR)
    except (MemoryError, RuntimeError) as err:
        if debug or not out_of_memory(err):
            raise
        print(f"[{name}] error: {memory_line(err)} (the traceback: --debug or DIAL_DEBUG=1)", file=sys.stderr)
        sys.exit(EXIT_ERROR)
    sys.exit(status if isinstance(status, int) else 0)
