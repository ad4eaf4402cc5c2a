"""The discovery console: a web page served from the discovery peer (``docs/console.md``).

People label crops by keyboard, curate the vocabulary, push or roll back bundles and watch
the fleet and the robots' live output. This package's top level imports nothing from the
web stack (the ``console`` extra), so the peer's config can name :class:`ConsoleCfg`
without it; :func:`start_console` imports Starlette and uvicorn only when a console runs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .config import ConsoleCfg

if TYPE_CHECKING:
    from .server import ConsoleServer

__all__ = ["ConsoleCfg", "make_console"]


def make_console(peer: Any, cfg: ConsoleCfg) -> ConsoleServer:
    """Check the console's config and bind its socket (errors before the peer starts); ``.start()`` serves."""
    from .server import ConsoleServer

    return ConsoleServer(peer, cfg)
