"""Applications strung together from the public commands and library calls.

- :mod:`a4d_edge.apps.recipe` — ``a4d-edge recipe default``: rebuild the shipped default model
  from nothing (world → [pretrain] → train → calibrate → export → evaluate → model card).
- :mod:`a4d_edge.apps.demo` — ``a4d-edge demo``: the whole discovery loop on the shipped model,
  five real processes over Zenoh on loopback (plan, listener, report).

Only the command line (``a4d_edge.cli``, ``a4d_edge/commands/demo.py``) imports this package:
an application uses the product, never the other way round.
"""
