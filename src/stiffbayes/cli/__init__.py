"""The ``stiffbayes`` command line (typer).

Each area registers its commands from its own module (``cli/<area>.py`` defines
``register(app)``). Errors a user can cause (:class:`StiffbayesError`) are printed on
one line to stderr and exit with status 2, never with a traceback.
"""

from __future__ import annotations

import importlib
import os
import sys

import typer

from stiffbayes.errors import StiffbayesError

__all__ = ["app", "main"]

app = typer.Typer(
    name="stiffbayes",
    help="Bayesian joint-stiffness identification for serial robots.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)



@app.callback()
def _root() -> None:
    """Bayesian joint-stiffness identification for serial robots (SI units inside)."""


# one module per area; each defines register(app)
_AREAS = ["kinematics", "data", "design", "campaign", "fit", "cache", "fleet"]

for _area in _AREAS:
    importlib.import_module(f"{__name__}.{_area}").register(app)


def main(argv: list[str] | None = None) -> None:
    """Entry point of the console script (exits with the command's status).

    Usage errors (unknown option, missing argument, bad value) and every
    :class:`StiffbayesError` print one line on stderr and exit 2; no traceback.
    """
    from typer.exceptions import Abort, TyperException

    try:
        rv = app(args=argv, prog_name="stiffbayes", standalone_mode=False)
    except StiffbayesError as exc:
        _fail(str(exc), 2)
    except TyperException as exc:  # typer's click: UsageError, BadParameter, ...
        code = getattr(exc, "exit_code", 2) or 2
        _fail(f"{exc.format_message()} (see 'stiffbayes --help')", code)
    except (Abort, EOFError):
        _fail("aborted", 1)
    except KeyboardInterrupt:
        _fail("interrupted", 130)
    sys.exit(rv if isinstance(rv, int) else 0)


def run() -> None:
    """The console script and ``python -m stiffbayes``: :func:`main`, then a quick exit.

    A process that has loaded jax and its executables spends 0.3-0.4 s in the
    interpreter's final teardown (freeing every module, compiled program and JIT
    region) after the command is done: a third of a warm ``fit`` or ``design``. The
    command's work is complete by then (its files closed and renamed into place), so
    this flushes the standard streams, waits for any non-daemon thread, runs the
    ``atexit`` handlers as a normal exit would, and ends with ``os._exit``, skipping
    only the teardown. In-process callers (tests, notebooks) use :func:`main`.
    """
    import atexit
    import threading

    from stiffbayes import _traces

    hint = _prefetch_key(sys.argv[1:])
    _traces.prefetch(hint, prepare=_register_kernel)
    try:
        main()
        code = 0
    except SystemExit as exc:
        code = exc.code
    if code is not None and not isinstance(code, int):  # sys.exit("message"), as the interpreter does
        print(code, file=sys.stderr)
        code = 1
    code = 0 if code is None else code
    if code == 0:
        _traces.write_prefetch(hint)
    for t in threading.enumerate():
        if t is not threading.main_thread() and not t.daemon:
            t.join()
    atexit._run_exitfuncs()
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):  # a closed pipe: nothing more can be said
        code = code or 1
    os._exit(code)


def _register_kernel() -> None:
    """The compiled kinematics kernel's FFI target (the prefetched programs may call it)."""
    from stiffbayes.kinematics import _native

    _native.available()


#: suffixes of the file arguments left out of a command's prefetch key
_FILE_SUFFIXES = (".csv", ".parquet", ".pq", ".nc", ".toml", ".json", ".sqlite", ".db", ".txt", ".md", ".html", ".png", ".svg")


def _prefetch_key(args: list[str]) -> tuple[str, ...]:
    """The words of a command line that pick its programs: commands, options and their
    non-file values (``fit data.csv --method nuts`` -> ``fit --method nuts``), so that the
    next ``fit`` of another table prefetches the same programs
    (:func:`stiffbayes._traces.prefetch`)."""
    return tuple(a for a in args if not (os.sep in a or a.lower().endswith(_FILE_SUFFIXES) or os.path.exists(a)))


def _fail(message: str, code: int) -> None:
    print(f"stiffbayes: error: {' '.join(message.split())}", file=sys.stderr)
    sys.exit(code)
