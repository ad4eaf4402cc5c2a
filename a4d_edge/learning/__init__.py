"""Learning an affordance axis from labelled embeddings, and measuring it.

Shared by the discovery peer (``a4d_edge.discovery``) and the evaluation harness
(``a4d_edge.evaluation``), which never imports the peer: the labelled sets and their
object-level splits (``data``), the two learners (``prototype``, ``text_learner``) and the
tables of an update (``calibration``). The figures they report (balanced accuracy, the best
constant guess) are ``a4d_edge/metrics.py``; the few-shot protocol every curve follows is
``a4d_edge/fewshot_harness.py``.
"""

TEXT, PROTOTYPE = "text", "prototype"
LEARNERS = (TEXT, PROTOTYPE)  # the learner names of [learn] learner, of --learner and of the eval report
