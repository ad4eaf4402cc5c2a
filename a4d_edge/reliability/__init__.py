"""The fault campaign, ``a4d-edge bench faults``: hostile inputs and failures against processes it starts.

Runtimes (``python -m a4d_edge.runtime run``) and discovery peers (``a4d-edge discover``) run
as child processes on loopback; the campaign talks to them over Zenoh and HTTP only. Entry
point :mod:`.faults`; a chat-completions test server :mod:`.chat_server`. Nothing of the
runtime imports this package.
"""
