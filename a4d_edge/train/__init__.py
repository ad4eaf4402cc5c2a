"""Fine-tuning with the A4D contrastive loss (torch; the ``train`` extra)."""

# Which tower trains: the image tower (text frozen), the text tower (the encoder stays fixed, so
# every update is a small axis bundle), or both. The one list: train, eval report and recipe read it.
VARIANTS = ("frozen_text", "frozen_vision", "unfrozen")


def checkpoint_epoch(path) -> int:
    """The epoch a ``…epoch<N>.pt`` checkpoint holds (-1 for a name without one): sorts checkpoints by number."""
    import re
    from pathlib import Path

    m = re.search(r"epoch(\d+)", Path(path).stem)
    return int(m.group(1)) if m else -1


def finished_epochs(out) -> int | None:
    """How many epochs the finished run in folder ``out`` trained (its report written), None if none finished there."""
    from pathlib import Path

    ckpts = sorted(Path(out).glob("checkpoint_epoch*.pt"), key=checkpoint_epoch)
    if not ckpts or not (Path(out) / "train_report.json").is_file():
        return None
    return checkpoint_epoch(ckpts[-1])
