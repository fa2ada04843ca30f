"""``python -m stiffbayes``: the command line (same as the ``stiffbayes`` console script)."""

from stiffbayes.cli import run

if __name__ == "__main__":
    run()
