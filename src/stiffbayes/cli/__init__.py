"""The ``stiffbayes`` command line (typer).

Each area registers its commands from its own module (``cli/<area>.py`` defines
``register(app)``). Errors a user can cause (:class:`StiffbayesError`) are printed on
one line to stderr and exit with status 2, never with a traceback.
"""

from __future__ import annotations

import importlib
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


def _fail(message: str, code: int) -> None:
    print(f"stiffbayes: error: {' '.join(message.split())}", file=sys.stderr)
    sys.exit(code)
