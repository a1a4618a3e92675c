"""Where a run stands: its history, the epoch best.pt keeps, and what a resume must check about it."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from deepvo.runtime.errors import InputError
from deepvo.runtime.evaluation.metrics import evaluate

from .checkpoint import BEST_FILE, Checkpoint, load_checkpoint, save_checkpoint
from .config import TrainConfig
from .data import SequenceData
from .model import DeepVO
from .setup import log

if TYPE_CHECKING:
    from .setup import Optimisation

# metrics.csv's column of each best_metric.
METRIC_COLUMNS = {"val_loss": "val_loss", "val_t_rel": "val_t_rel_pct"}


def metric_value(row: dict[str, float | int | str], best_metric: str) -> float:
    """A metrics.csv row's figure of ``best_metric``; a missing one (a non-finite trajectory) never wins."""
    value = row[METRIC_COLUMNS[best_metric]]
    return math.inf if value == "" else float(value)


@dataclass(frozen=True)
class Progress:
    """Where the run stands after ``epoch`` whole epochs: what early stopping, best.pt and resume need."""

    epoch: int = 0
    best_loss: float = math.inf
    bad_epochs: int = 0  # since the validation loss last improved: early stopping
    best_value: float = math.inf  # of the run's best_metric
    best_epoch: int = 0  # the 1-based epoch best.pt holds, 0 before any had a finite figure
    history: tuple[dict[str, float | int | str], ...] = field(default_factory=tuple)

    def after(self, row: dict[str, float | int | str], best_metric: str) -> Progress:
        loss, value = metric_value(row, "val_loss"), metric_value(row, best_metric)
        improved, best = loss < self.best_loss, value < self.best_value
        return Progress(
            epoch=self.epoch + 1,
            best_loss=loss if improved else self.best_loss,
            bad_epochs=0 if improved else self.bad_epochs + 1,
            best_value=value if best else self.best_value,
            best_epoch=self.epoch + 1 if best else self.best_epoch,
            history=(*self.history, row),
        )

    @classmethod
    def replay(cls, history: list[dict[str, float | int | str]], best_metric: str) -> Progress:
        """The progress a run with this history had, judged by ``best_metric``."""
        progress = cls()
        for row in history:
            progress = progress.after(row, best_metric)
        return progress

    def extra(self, opt: Optimisation, *, interrupted: bool) -> dict:
        """The checkpoint's ``extra``: everything resume restores beyond the weights and optimiser."""
        return {"history": list(self.history), "scaler": opt.scaler.state_dict(), "interrupted": interrupted}


def keep_best(
    out_dir: Path,
    progress: Progress,
    resume_from: Checkpoint,
    model: DeepVO,
    cfg: TrainConfig,
    *,
    write: bool,
) -> None:
    """Make sure best.pt holds the best epoch by ``cfg.best_metric`` when a resume changes that metric.

    The new metric can move the best epoch: to the resumed one, whose weights last.pt holds (rank 0
    ``write``s them to best.pt), or to an earlier one, whose weights were not kept unless best.pt
    has them. Every rank decides alike, so a refusal stops them all.
    """
    if cfg.best_metric == resume_from.train_config.best_metric:
        return  # best.pt was chosen by this metric as the run went
    best_epoch, path = progress.best_epoch, out_dir / BEST_FILE
    held = load_checkpoint(path).epoch if path.is_file() else None
    if best_epoch in (0, held):
        return
    if best_epoch == resume_from.epoch and not resume_from.extra["interrupted"]:
        if write:
            save_checkpoint(path, model=model, train_config=cfg, epoch=best_epoch, extra=resume_from.extra)
            log(f"{path} is now epoch {best_epoch}, the best by {cfg.best_metric}")
        return
    holds = f"{path} holds epoch {held}" if held is not None else f"there is no {path}"
    raise InputError(
        f"by {cfg.best_metric} the best epoch is {best_epoch}, but {holds} and epoch {best_epoch}'s "
        f"weights were not kept; start a new run to select by {cfg.best_metric}"
    )


def check_best_metric(cfg: TrainConfig, val_seqs: list[SequenceData]) -> None:
    """A t_rel to select by needs every validation drive to hold a KITTI segment (over 100 m)."""
    if cfg.best_metric != "val_t_rel":
        return
    short = [s.name for s in val_seqs if evaluate(s.poses_world_cam, s.poses_world_cam).t_rel_pct is None]
    if short:
        raise InputError(
            f"best_metric val_t_rel needs validation drives of over 100 m; {', '.join(short)} "
            "are shorter (choose val_loss, or longer drives)"
        )
