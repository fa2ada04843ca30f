"""The ``stiffbayes`` command line (typer).

Each area registers its commands from its own module (``cli/<area>.py`` defines
``register(app)``). Errors a user can cause (:class:`StiffbayesError`) are printed on
one line to stderr and exit with status 2, never with a traceback.
"""

from __future__ import annotations

import importlib
import sys

import typer

from ..errors import StiffbayesError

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
_AREAS = ["kinematics"]

for _area in _AREAS:
    importlib.import_module(f"{__name__}.{_area}").register(app)


def main(argv: list[str] | None = None) -> None:
    """Entry point of the console script (exits with the command's status)."""
    try:
        app(args=argv, prog_name="stiffbayes")
    except StiffbayesError as exc:
        msg = " ".join(str(exc).split())
        print(f"stiffbayes: error: {msg}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("stiffbayes: interrupted", file=sys.stderr)
        sys.exit(130)
