"""Fine-tuning with the A4D contrastive loss (torch; the ``train`` extra)."""
