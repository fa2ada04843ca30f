"""CLI commands of the compilation cache: ``stiffbayes cache info|clear``.

``stiffbayes cache info [--json]`` shows where JAX's persistent compilation cache lives
(:mod:`stiffbayes._cache`: ``$STIFFBAYES_CACHE_DIR``, else ``$XDG_CACHE_HOME/stiffbayes/jax``,
else ``~/.cache/stiffbayes/jax``), whether it is on (``STIFFBAYES_CACHE=0`` turns it off),
the sub-folder this machine and these versions use, and how much it holds.
``stiffbayes cache clear`` empties it.
"""

from __future__ import annotations

import typer

from stiffbayes.cli._common import OneLineCommand, print_json

__all__ = ["register"]


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


def info_command(as_json: bool = typer.Option(False, "--json", help="Print JSON.")) -> None:
    """Where the compilation cache is, whether it is on, and what it holds."""
    from stiffbayes._cache import cache_info

    info = cache_info()
    if as_json:
        print_json(info)
        return
    print(f"compilation cache: {'on' if info['enabled'] else 'off (STIFFBAYES_CACHE=0)'}")
    print(f"root:    {info['root']}")
    print(f"current: {info['current']}")
    print(f"holds:   {info['entries']} files, {_size(info['bytes'])} in {len(info['folders'])} folder(s)")
    for f in info["folders"]:
        mark = "*" if f["folder"] == info["current"] else " "
        print(f"  {mark} {f['folder']}: {f['entries']} files, {_size(f['bytes'])}")


def clear_command() -> None:
    """Remove every cached executable (the next run of each command compiles again)."""
    from stiffbayes._cache import cache_root, clear_cache

    freed = clear_cache()
    print(f"cleared {cache_root()} ({_size(freed)})")


def register(app: typer.Typer) -> None:
    cache = typer.Typer(help="JAX's persistent compilation cache (info, clear).", no_args_is_help=True)
    cache.command("info", cls=OneLineCommand)(info_command)
    cache.command("clear", cls=OneLineCommand)(clear_command)
    app.add_typer(cache, name="cache")
