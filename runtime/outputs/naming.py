"""Where a run's files go: the prefix from --out or the source's name, checked clear of the inputs."""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import InputError
from ..files import check_output_paths
from ..sources.readers import SourceSpec
from .writers import OutputPaths


def output_prefix(out: str | None, spec: SourceSpec) -> Path:
    """--out as a prefix; a folder (., .., or ending in /) holds the source's name; none: the current folder."""
    if out is None:
        return spec.default_prefix()
    if not out.strip():
        # Path("") is ".", whose prefix writes hidden files named ..csv, ..geojson ...
        raise InputError(
            "--out is empty; expected a prefix (runs/drive -> runs/drive.csv ...) or a folder (runs/)"
        )
    if out.endswith(("/", os.sep)) or os.path.basename(out) in (".", ".."):
        return Path(out) / spec.default_prefix().name
    return Path(out)


def check_run_outputs(paths: OutputPaths, views: dict[str, Path], spec: SourceSpec, model_dir: Path) -> None:
    """Outputs (the views too) must be files, distinct, and clear of the source and the model (before any work)."""
    files, folders = spec.inputs()
    outputs = [(f"--{key}", path) for key, path in paths.items()] + list(views.items())
    check_output_paths(outputs, protected_files=files, protected_dirs=[*folders, model_dir])
