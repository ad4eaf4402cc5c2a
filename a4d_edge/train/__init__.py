"""Fine-tuning with the A4D contrastive loss (torch; the ``train`` extra)."""

# Which tower trains: the image tower (text frozen), the text tower (the encoder stays fixed, so
# every update is a small axis bundle), or both. The one list: train, eval report and recipe read it.
VARIANTS = ("frozen_text", "frozen_vision", "unfrozen")


def finished_epochs(out) -> int | None:
    """How many epochs the finished run in folder ``out`` trained (its report written), None if none finished there."""
    import re
    from pathlib import Path

    def epoch(p: Path) -> int:
        m = re.search(r"epoch(\d+)", p.stem)
        return int(m.group(1)) if m else -1

    ckpts = sorted(Path(out).glob("checkpoint_epoch*.pt"), key=epoch)
    if not ckpts or not (Path(out) / "train_report.json").is_file():
        return None
    return epoch(ckpts[-1])
