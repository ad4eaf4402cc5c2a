"""The chat-completions test server: the package's own (:mod:`a4d_edge.reliability.chat_server`).

Replies come from a script, then from ``route(request_body)`` if set, then ``default``;
every request is recorded with its headers and JSON body.
"""

from a4d_edge.reliability.chat_server import ChatServer, Reply, completion

__all__ = ["ChatServer", "Reply", "completion"]
