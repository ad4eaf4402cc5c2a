"""Fine-tuning with the A4D contrastive loss (torch; the ``train`` extra)."""

# Which tower trains: the image tower (text frozen), the text tower (the encoder stays fixed, so
# every update is a small axis bundle), or both. The one list: train, eval report and recipe read it.
VARIANTS = ("frozen_text", "frozen_vision", "unfrozen")
