"""Hostile runs against vo-run's outputs: paths that name inputs, directories, pipes, a full disk, a second run.

Each case states the input and the one-line ``vo-run: error: ...`` or the files expected, and that no
file outside the outputs the command names changed. Process-level cases (pipes, concurrent runs, a full
disk, signals) run the real entry point in subprocesses.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from deepvo.runtime.outputs import lines as lines_module
from deepvo.runtime.poses.formats import read_kitti_poses, read_tum_trajectory

pytest.importorskip(
    "onnx", reason="builds its test models with onnx: pip install 'deepvo[export]' (or onnx alone)"
)
HAVE_FOLIUM = importlib.util.find_spec("folium") is not None

RUN_MAIN = "from deepvo.runtime.cli.run import main; main()"
ORIGIN = ("--origin", "49.0,8.4")


# ---------------------------------------------------------------- vo-run: outputs


def test_an_output_naming_the_source_video_is_refused(
    work, snapshot, assert_only_changed, assert_one_line_error, vo_run
):
    before = snapshot(work)
    result = vo_run(work / "in.avi", "--model", work / "model", "--out", work / "o", "--tum", work / "in.avi")
    assert_one_line_error(result, "vo-run", "--tum", "would overwrite the input")
    assert_only_changed(before, work)


def test_an_output_linked_to_the_source_is_refused(
    work, snapshot, assert_only_changed, assert_one_line_error, vo_run
):
    (work / "alias.txt").symlink_to(work / "in.avi")
    os.link(work / "in.avi", work / "hard.txt")
    before = snapshot(work)
    for option, path in (("--kitti", "alias.txt"), ("--csv", "hard.txt")):
        result = vo_run(work / "in.avi", "--model", work / "model", "--out", work / "o", option, work / path)
        assert_one_line_error(result, "vo-run", option, "would overwrite the input")
    assert_only_changed(before, work)


def test_one_file_for_several_outputs_is_refused(
    work, snapshot, assert_only_changed, assert_one_line_error, vo_run
):
    before = snapshot(work)
    a = work / "a"
    result = vo_run(work / "in.avi", "--model", work / "model", "--csv", a, "--kitti", a, "--tum", a)
    assert_one_line_error(result, "vo-run", "is the same file as")
    assert_only_changed(before, work)


@pytest.mark.parametrize("option", ["--geojson", "--csv", "--kitti", "--tum"])
def test_a_directory_where_a_file_is_expected_is_refused_up_front(
    work, option, snapshot, assert_only_changed, assert_one_line_error, vo_run
):
    (work / "taken").mkdir()
    before = snapshot(work)
    result = vo_run(
        work / "in.avi", "--model", work / "model", "--out", work / "o", *ORIGIN, option, work / "taken"
    )
    assert_one_line_error(result, "vo-run", option, "expected a file name, got an existing directory")
    assert_only_changed(before, work)  # no partial files beside it


@pytest.mark.parametrize("where", ["frames", "model"])
def test_outputs_inside_the_source_or_model_folder_are_refused(
    work, where, snapshot, assert_only_changed, assert_one_line_error, vo_run
):
    before = snapshot(work)
    result = vo_run(work / "frames", "--model", work / "model", "--out", work / where / "run")
    assert_one_line_error(result, "vo-run", "is inside the input folder")
    assert_only_changed(before, work)


def test_an_empty_out_is_refused(work, snapshot, assert_only_changed, assert_one_line_error, vo_run):
    # Input: vo-run --out "". Expected: one line "--out is empty", nothing written (it wrote ..csv, ..geojson).
    before = snapshot(work)
    result = vo_run(work / "in.avi", "--model", work / "model", "--out", "")
    assert_one_line_error(result, "vo-run", "--out is empty; expected a prefix")
    assert_only_changed(before, work)


@pytest.mark.parametrize(("out", "folder"), [(".", ""), ("runs/", "runs"), ("runs/.", "runs")])
def test_an_out_folder_holds_the_files_named_after_the_source(work, out, folder, monkeypatch, vo_run):
    # Input: vo-run in.avi --out . (or runs/, runs/.), run in the scratch folder. Expected: FOLDER/in.csv,
    # in.kitti.txt, in.tum.txt, in.geojson, and no hidden ..csv-style file.
    monkeypatch.chdir(work)
    result = vo_run("in.avi", "--model", work / "model", "--out", out)
    assert result.exit_code == 0, result.output
    written = {p.name for p in (work / folder).glob("in.*")} - {"in.avi"}
    assert written == {"in.csv", "in.geojson", "in.kitti.txt", "in.tum.txt"}
    assert len(read_kitti_poses(work / folder / "in.kitti.txt")) == 6
    assert not [p for p in work.rglob(".*") if p.is_file()]


def test_dev_null_takes_several_outputs(work, vo_run):
    result = vo_run(
        work / "frames",
        "--model",
        work / "model",
        "--out",
        work / "o",
        "--csv",
        os.devnull,
        "--tum",
        os.devnull,
    )
    assert result.exit_code == 0, result.output
    assert len(read_kitti_poses(work / "o.kitti.txt")) == 6


def test_pipes_dev_stdout_and_dev_null_past_the_fsync_interval(
    tmp_path, tiny_model, make_frames, snapshot, assert_only_changed, write_frames
):
    # 150 rows cross writers' fsync interval (100), where fsync on a pipe used to raise EINVAL.
    folder = write_frames(tmp_path / "frames", make_frames(150, height=24, width=40))
    before = snapshot(tmp_path)
    shell = (
        f"{sys.executable} -c '{RUN_MAIN}' {folder} --model {tiny_model} --out {tmp_path / 'p'} "
        f"--tum /dev/stdout --csv /dev/null {' '.join(ORIGIN)} | cat"
    )
    done = subprocess.run(
        ["bash", "-o", "pipefail", "-c", shell], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    rows = [line.split() for line in done.stdout.splitlines()]
    assert len(rows) == 150 and all(len(r) == 8 for r in rows)
    assert len(read_kitti_poses(tmp_path / "p.kitti.txt")) == 150
    json.loads((tmp_path / "p.geojson").read_text())
    # With an origin the map (PREFIX.html) is a default output too, where folium is installed.
    assert_only_changed(
        before, tmp_path, {"p.kitti.txt", "p.geojson"} | ({"p.html"} if HAVE_FOLIUM else set())
    )


def test_a_second_run_on_the_same_prefix_is_refused_while_the_first_runs(
    wait_for_rows, tmp_path, tiny_model, long_folder, assert_one_line_error, vo_run_process
):
    prefix = tmp_path / "shared"
    first = vo_run_process(long_folder, "--model", tiny_model, "--out", prefix, *ORIGIN)
    try:
        wait_for_rows(Path(f"{prefix}.csv"), 20, first)
        second = vo_run_process(long_folder, "--model", tiny_model, "--out", prefix, *ORIGIN)
        _, stderr = second.communicate(timeout=60)
        assert_one_line_error((second.returncode, stderr), "vo-run", "being written by another run")
        assert first.poll() is None  # the first run goes on, undisturbed
    finally:
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=60)
    assert first.returncode == 130
    csv_rows = Path(f"{prefix}.csv").read_text().splitlines()[1:]
    kitti = read_kitti_poses(Path(f"{prefix}.kitti.txt"))
    stamps, _ = read_tum_trajectory(Path(f"{prefix}.tum.txt"))
    assert len(csv_rows) == len(kitti) == len(stamps) >= 20
    assert [int(r.split(",")[0]) for r in csv_rows] == list(range(len(kitti)))  # no interleaved lines
    assert not list(tmp_path.glob(".*tmp")) and not list(tmp_path.glob("*.part"))


def mount_tmpfs(path: Path, size_bytes: int) -> str | None:
    """Mount a tmpfs of ``size_bytes`` at ``path``: None once done, else why this machine cannot."""
    path.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return "mounting a tmpfs needs root and mount(8)"
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs", str(path)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        return f"mount -t tmpfs failed: {done.stderr.strip()}"
    # Some sandboxes accept the mount but not its size: that disk never fills. Page rounding stays under 2x.
    stats = os.statvfs(path)
    if stats.f_blocks * stats.f_frsize > 2 * size_bytes:
        subprocess.run(["umount", str(path)], check=False)
        return f"the tmpfs ignores size={size_bytes} (it holds {stats.f_blocks * stats.f_frsize} bytes)"
    return None


def test_a_full_disk_is_one_line_with_every_part_cut_to_its_last_row(
    tmp_path, tiny_model, long_folder, assert_one_line_error, vo_run_process
):
    disk = tmp_path / "disk"
    why = mount_tmpfs(disk, 200 * 1024)
    if why is not None:
        pytest.skip(f"cannot make a 200 KB disk here ({why}); the injected-error test covers the logic")
    try:
        prefix = disk / "run"
        # --motion deepvo: no intrinsics warning for the uncalibrated folder, and the disk fills fast.
        process = vo_run_process(
            long_folder, "--model", tiny_model, "--out", prefix, "--motion", "deepvo", *ORIGIN
        )
        _, stderr = process.communicate(timeout=300)
        line = assert_one_line_error((process.returncode, stderr.split("\n", 1)[1]), "vo-run")
        assert "No space left on device" in line and "all complete, are kept in" in line
        kitti = read_kitti_poses(Path(f"{prefix}.kitti.txt.part"))  # parses: no partial last line
        stamps, _ = read_tum_trajectory(Path(f"{prefix}.tum.txt.part"))
        csv_rows = Path(f"{prefix}.csv.part").read_text().splitlines()[1:]
        assert len(kitti) == len(stamps) == len(csv_rows) > 0
        assert Path(f"{prefix}.csv.part").read_text().endswith("\n")
        doc = json.loads(Path(f"{prefix}.geojson.part").read_text())
        assert doc["features"][0]["properties"]["complete"] is False
        # A failed run never takes a finished name: only the parts, no temporary file.
        assert sorted(p.name for p in disk.iterdir()) == [
            "run.csv.part",
            "run.geojson.part",
            "run.kitti.txt.part",
            "run.tum.txt.part",
        ]
    finally:
        subprocess.run(["umount", str(disk)], check=False)


@pytest.mark.parametrize("errno_name", ["ENOSPC", "EIO"])
def test_a_failing_write_keeps_the_previous_set_and_cuts_every_part_to_the_same_last_row(
    work, monkeypatch, errno_name, snapshot, assert_only_changed, vo_run
):
    # Input: a finished run's set, then a rerun whose KITTI part fails at its 4th row, after the CSV
    # took that frame's row. Expected: one line; the previous set unchanged; the parts hold 3 rows each.
    import errno

    assert vo_run(work / "frames", "--model", work / "model", "--out", work / "o", *ORIGIN).exit_code == 0
    real_write = os.write
    kitti_rows = []

    def failing_write(fd, data):
        if os.readlink(f"/proc/self/fd/{fd}").endswith(".kitti.txt.part"):
            kitti_rows.append(data)
            if len(kitti_rows) == 4:
                real_write(fd, bytes(data)[:10])  # a partial line reaches the disk first
                raise OSError(getattr(errno, errno_name), os.strerror(getattr(errno, errno_name)))
        return real_write(fd, data)

    monkeypatch.setattr(lines_module, "write_all", lambda fd, data: failing_write(fd, bytes(data)))
    before = snapshot(work)
    result = vo_run(work / "frames", "--model", work / "model", "--out", work / "o", *ORIGIN)
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert os.strerror(getattr(errno, errno_name)) in result.stderr.splitlines()[-1]
    assert "the first 3 rows, all complete, are kept in " in result.stderr
    assert "the previous outputs are unchanged" in result.stderr
    assert len(read_kitti_poses(work / "o.kitti.txt.part")) == 3
    assert len((work / "o.csv.part").read_text().splitlines()) == 1 + 3
    assert len(read_tum_trajectory(work / "o.tum.txt.part")[0]) == 3
    doc = json.loads((work / "o.geojson.part").read_text())
    assert doc["features"][0]["properties"]["complete"] is False
    parts = {"o.csv.part", "o.kitti.txt.part", "o.tum.txt.part", "o.geojson.part"}
    assert_only_changed(before, work, parts | {"o.html"})  # the map is drawn only by a finished run
    assert not (work / "o.html").exists() or "o.html" in before


def test_the_geojson_says_incomplete_after_an_interrupt(
    wait_for_rows, tmp_path, tiny_model, long_folder, vo_run_process
):
    prefix = tmp_path / "cut"
    process = vo_run_process(long_folder, "--model", tiny_model, "--out", prefix, *ORIGIN)
    wait_for_rows(Path(f"{prefix}.csv"), 30, process)
    process.send_signal(signal.SIGTERM)
    process.communicate(timeout=60)
    assert process.returncode == 130
    props = json.loads(Path(f"{prefix}.geojson").read_text())["features"][0]["properties"]
    assert props["complete"] is False and props["frames"] == len(
        read_kitti_poses(Path(f"{prefix}.kitti.txt"))
    )


def test_a_run_refused_at_its_first_frame_leaves_the_previous_set_untouched(
    work, snapshot, assert_only_changed, assert_one_line_error, vo_run
):
    # Input: a finished run on prefix o, then a rerun whose principal point lies outside the frames
    # (refused when the first frame's size is known). Expected: one line; every file of the first
    # run as it was (the CSV once was cut to its header, KITTI and TUM to 0 bytes); no part left.
    assert vo_run(work / "frames", "--model", work / "model", "--out", work / "o", *ORIGIN).exit_code == 0
    before = snapshot(work)
    result = vo_run(
        work / "frames",
        "--model",
        work / "model",
        "--out",
        work / "o",
        *ORIGIN,
        "--intrinsics",
        "200,200,5000,50",
    )
    assert "Traceback" not in result.stderr  # the run started (its model line), then one error line
    assert_one_line_error(
        (result.exit_code, result.stderr.strip().splitlines()[-1]), "vo-run", "principal point"
    )
    assert_only_changed(before, work)


def test_a_failed_run_leaves_no_file_that_reads_as_a_trajectory(
    work, snapshot, assert_only_changed, assert_one_line_error, vo_run
):
    # Input: a folder of undecodable images. Expected: one line "no usable frame", and no CSV, KITTI,
    # TUM or GeoJSON (they once held identity poses: a car standing still).
    bad = work / "bad"
    bad.mkdir()
    for k in range(4):
        (bad / f"{k:06d}.png").write_bytes(b"not a png")
    before = snapshot(work)
    result = vo_run(bad, "--model", work / "model", "--out", work / "b", *ORIGIN)
    assert "Traceback" not in result.stderr  # the run started (its model line), then one error line
    assert_one_line_error(
        (result.exit_code, result.stderr.strip().splitlines()[-1]), "vo-run", "no usable frame in the source"
    )
    assert_only_changed(before, work)


def _leave_parts(work: Path, vo_run) -> dict[str, str]:
    """A run's four files renamed to o.NAME.part, as a killed run leaves them; their texts by part name."""
    assert vo_run(work / "frames", "--model", work / "model", "--out", work / "k", *ORIGIN).exit_code == 0
    parts = {}
    for suffix in (".csv", ".geojson", ".kitti.txt", ".tum.txt"):
        part = work / f"o{suffix}.part"
        (work / f"k{suffix}").rename(part)
        parts[part.name] = part.read_text()
    return parts


def test_a_killed_runs_parts_are_taken_over(work, vo_run):
    # Input: o.csv.part, o.geojson.part, o.kitti.txt.part, o.tum.txt.part as a killed run left them (an
    # earlier run's rows), then vo-run --out o. Expected: exit 0, the four files of this run, no part left.
    _leave_parts(work, vo_run)
    (work / "o.kitti.txt.part").write_text("")  # killed before its first row
    result = vo_run(work / "in.avi", "--model", work / "model", "--out", work / "o", *ORIGIN)
    assert result.exit_code == 0, result.output
    assert not list(work.glob("o.*.part"))
    assert len(read_kitti_poses(work / "o.kitti.txt")) == 6
    assert json.loads((work / "o.geojson").read_text())["features"][0]["properties"]["complete"] is True


@pytest.mark.parametrize(
    ("part", "make", "fragment"),
    [
        ("o.csv.part", lambda p, w: p.write_text("my notes\n"), "o.csv.part exists and is not a csv part"),
        ("o.csv.part", lambda p, w: p.write_text("frame,time_s\n"), "is not a csv part that vo-run wrote"),
        ("o.kitti.txt.part", lambda p, w: p.write_text("1 2 3\n"), "is not a kitti part that vo-run wrote"),
        ("o.tum.txt.part", lambda p, w: p.write_bytes(b"\xff\xfe\n"), "is not a tum part that vo-run wrote"),
        (
            "o.geojson.part",
            lambda p, w: p.write_text('{"type": "FeatureCollection", "features": []}'),
            "geojson",
        ),
        ("o.kitti.txt.part", lambda p, w: p.symlink_to(w / "mine.txt"), "is a symbolic link"),
        ("o.kitti.txt.part", lambda p, w: os.link(w / "mine.txt", p), "is a file with 2 hard links"),
        ("o.tum.txt.part", lambda p, w: p.mkdir(), "is not a regular file"),
    ],
)
def test_a_part_we_did_not_write_is_never_taken_over(
    work, part, make, fragment, snapshot, assert_only_changed, assert_one_line_error, vo_run
):
    # Input: a killed run's parts but one, PART, made by someone else (MAKE: notes, a wrong header, short
    # rows, binary, a foreign GeoJSON, a link or hard link to mine.txt, a folder). Expected: one line naming
    # PART and why; nothing changes: not mine.txt (a link was written through), not the other parts.
    parts = _leave_parts(work, vo_run)
    (work / "mine.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")  # reads as a KITTI row, but not ours
    (work / part).unlink()
    make(work / part, work)
    before = snapshot(work)
    result = vo_run(work / "in.avi", "--model", work / "model", "--out", work / "o", *ORIGIN)
    assert_one_line_error(result, "vo-run", str(work / part), fragment, "never a file it did not write")
    assert_only_changed(before, work)
    assert all((work / name).read_text() == text for name, text in parts.items() if name != part)
