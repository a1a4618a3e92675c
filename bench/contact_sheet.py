"""Contact sheet: randomised synthetic frames (vo-synth --poses --randomize) beside real KITTI frames.

Renders one frame of each of a dozen randomised worlds along real KITTI trajectories (camera 0,
gray, as the model sees them) and tiles them above frames of the real KITTI 06 clip, read in place
from ../shared/data (only the rendered sheet is written)::

    python bench/contact_sheet.py --out bench/results/contact_sheet.png
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Annotated

import cv2
import numpy as np
import typer
from common import KITTI_CLIP, SHARED_DATA

from deepvo.runtime.cli.common import make_app, reports_errors
from deepvo.runtime.synth import generate_dataset, load_path

app = make_app(__doc__)
TILE = (384, 128)
# (trajectory, first frame): stretches with turns, straights and stops; 06 and 01 are left out.
STRETCHES = (
    ("00", 100), ("00", 2500), ("02", 800), ("03", 300),
    ("05", 1200), ("05", 2300), ("07", 600), ("08", 1500),
    ("08", 3200), ("09", 900), ("10", 400), ("04", 100),
)  # fmt: skip


def _label(image: np.ndarray, text: str) -> np.ndarray:
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    (width, height), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.42, 1)
    cv2.rectangle(out, (0, 0), (width + 10, height + 10), (0, 0, 0), cv2.FILLED)
    cv2.putText(out, text, (5, height + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    return out


@app.command()
@reports_errors("bench/contact_sheet.py")
def command(
    out: Annotated[Path, typer.Option(help="PNG to write.")] = Path("build/bench/contact_sheet.png"),
    seed: Annotated[int, typer.Option(help="vo-synth seed of the worlds.")] = 15,
    poses_dir: Annotated[Path, typer.Option(help="KITTI ground-truth poses.")] = SHARED_DATA
    / "kitti_gt_poses",
    kitti_clip: Annotated[Path, typer.Option(help="The real KITTI 06 clip.")] = KITTI_CLIP,
    columns: Annotated[int, typer.Option(help="Tiles per row.")] = 4,
) -> None:
    """Render the sheet."""
    tiles = []
    with tempfile.TemporaryDirectory(prefix="deepvo-sheet-") as tmp:
        for k, (trajectory, start) in enumerate(STRETCHES):
            name = f"s{k:02d}"
            # Three frames, so the middle one has motion blur from both neighbours' motion.
            poses = load_path(poses_dir / f"{trajectory}.txt", start=start, frames=3)
            generate_dataset(
                Path(tmp), sequences=[name], frames=3, seed=seed, width=TILE[0], height=TILE[1],
                path_poses=poses, randomize=True,
            )  # fmt: skip
            image = cv2.imread(
                str(Path(tmp) / "sequences" / name / "image_0" / "000001.png"), cv2.IMREAD_GRAYSCALE
            )
            tiles.append(_label(image, f"synthetic, KITTI {trajectory} path, frame {start + 1}"))
    images = sorted((kitti_clip / "sequences" / "06" / "image_0").glob("*.png"))
    for path in images[:: max(1, len(images) // columns)][:columns]:
        real = cv2.resize(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE), TILE, interpolation=cv2.INTER_AREA)
        tiles.append(_label(real, f"real KITTI 06, frame {int(path.stem)}"))
    rows = [np.concatenate(tiles[i : i + columns], axis=1) for i in range(0, len(tiles), columns)]
    sheet = np.concatenate([r for r in rows if r.shape[1] == columns * TILE[0]], axis=0)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), sheet, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"cannot write {out}")
    print(f"wrote {out} ({sheet.shape[1]}x{sheet.shape[0]}, {len(tiles)} tiles)")


if __name__ == "__main__":
    app()
