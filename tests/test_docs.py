"""The README's and docs/'s figures are the recorded bench JSON's, their links resolve, and the bench
commands they show never overwrite the committed records."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


def read(name: str) -> str:
    return (REPO / name).read_text()


def record(name: str) -> dict:
    return json.loads((RESULTS / name).read_text())


def table_after(text: str, header_start: str) -> list[dict[str, str]]:
    """The markdown table whose header row starts with ``header_start``, as dicts; blank first cells
    carry the row above's (the docs' way of grouping rows)."""
    start = text.index(header_start)
    lines = []
    for line in text[start:].splitlines():
        if not line.startswith("|"):
            break
        lines.append([cell.strip() for cell in line.strip().strip("|").split("|")])
    header, rows = lines[0], lines[2:]
    header = [
        name if name not in header[:i] else f"{name} 2" for i, name in enumerate(header)
    ]  # a repeated name
    out, first = [], ""
    for cells in rows:
        first = cells[0] or first
        out.append(dict(zip(header, [first, *cells[1:]], strict=True)))
    return out


def json_tables(markdown: list[str]) -> dict[str, dict[str, dict[str, str]]]:
    """A bench's ``tables_markdown`` -> {sequence: {method: {column: cell}}}."""
    tables = {}
    for block in markdown:
        sequence = re.match(r"### (\S+)", block)[1]
        rows = table_after(block, "| method |")
        tables[sequence] = {row["method"]: row for row in rows}
    return tables


def number(cell: str) -> float | None:
    """The first number of a cell (bold and parenthesised extras ignored); None for null and dashes."""
    cell = cell.replace("**", "").strip()
    if cell in ("null", "–", "-"):
        return None
    return float(re.match(r"-?[0-9.]+", cell)[0])


def decimals(cell: str) -> int:
    match = re.match(r"-?[0-9]+\.([0-9]+)", cell.replace("**", "").strip())
    return len(match[1]) if match else 0


def assert_same(page_cell: str, json_cell: str, where: str) -> None:
    if page_cell == "":
        return
    shown, recorded = number(page_cell), number(json_cell)
    assert (shown is None) == (recorded is None), f"{where}: {page_cell!r} against {json_cell!r}"
    if shown is not None:
        # Half a unit of the page's last digit, plus the JSON table's own rounding (4 decimals).
        assert abs(shown - recorded) <= 0.5 * 10 ** -decimals(page_cell) + 5e-5 + 1e-9, (
            f"{where}: {page_cell!r} against {json_cell!r}"
        )


def check_table(rows, recorded, sequence_of, method_of, columns=None):
    for row in rows:
        sequence, method = sequence_of(row), method_of(row)
        json_row = recorded[sequence][method]
        for column in columns or [c for c in row if c in json_row and c != "method"]:
            page_column, json_column = column if isinstance(column, tuple) else (column, column)
            assert_same(row[page_column], json_row[json_column], f"{sequence} {method} {page_column}")


def sequence_by_number(row: dict) -> str:
    first = next(iter(row.values()))
    if "KITTI 06 clip" in first:
        return "kitti_06"
    return re.search(r"\b(h?\d\d)\b", first)[1]


# docs/results.md's tables of the bench records: (header, rows, record, the doc's method names -> the record's).
RESULT_TABLES = {
    "accuracy": (
        "| test drive | method | t_rel % (none) | t_rel % (sim3) |",
        12,
        "accuracy.json",
        {"DeepVO quickstart": "deepvo (quickstart)", "DeepVO dis": "deepvo (dis)"},
    ),
    "hybrid": (
        "| test drive | method | t_rel % (none) | ATE m (none) |",
        15,
        "accuracy_hybrid.json",
        {
            "DeepVO head alone": "deepvo (quickstart)",
            "hybrid, head scale": "hybrid head scale (quickstart)",
            "hybrid, ground scale (vo-run's default)": "hybrid ground scale (quickstart)",
        },
    ),
    "shipped model": (
        "| test | method | ATE m (none) | distance ratio |",
        15,
        "pretrained_accuracy.json",
        {
            "DeepVO (pure, `--motion deepvo`)": "deepvo",
            "hybrid, ground scale (vo-run's default)": "hybrid ground scale",
            "hybrid, head scale": "hybrid head scale",
        },
    ),
}


@pytest.mark.parametrize("table", RESULT_TABLES)
def test_results_table_is_the_record(table):
    header, count, json_file, names = RESULT_TABLES[table]
    rows = table_after(read("docs/results.md"), header)
    assert len(rows) == count
    check_table(
        rows,
        json_tables(record(json_file)["tables_markdown"]),
        sequence_by_number,
        lambda row: names.get(row["method"], row["method"]),
    )


def test_quickstart_rows_recorded_by_the_bench_are_its_figures():
    # The baselines depend only on the seeded drives, so they are every machine's; the bench's own
    # quickstart model is the Xeon row. The other machines' rows were printed by make demo, not recorded.
    rows = table_after(read("docs/results.md"), "| method | t_rel % | r_rel deg/100m | ATE m |")
    recorded = json_tables(record("accuracy.json")["tables_markdown"])["04"]
    names = {
        "DeepVO (quickstart preset), `accuracy.json`'s Xeon": "deepvo (quickstart)",
        "constant velocity (mean training motion), every machine": "constant velocity",
        "zero motion, every machine": "zero motion",
    }
    columns = [
        ("t_rel %", "t_rel % (none)"),
        ("r_rel deg/100m", "r_rel deg/100m"),
        ("ATE m", "ATE m (none)"),
        ("RPE m/frame", "RPE m/frame"),
        ("RPE deg/frame", "RPE deg/frame"),
    ]
    checked = [row for row in rows if row["method"] in names]
    assert len(checked) == 3
    check_table(checked, {"04": recorded}, lambda row: "04", lambda row: names[row["method"]], columns)
    # The README's range is the table's.
    model_rows = [row for row in rows if row["method"].startswith("DeepVO")]
    t_rel = [number(row["t_rel %"]) for row in model_rows]
    ate = [number(row["ATE m"]) for row in model_rows]
    assert f"t_rel {min(t_rel):.1f}–{max(t_rel):.1f} % and ATE {min(ate):.1f}–{max(ate):.1f} m" in " ".join(
        read("README.md").split()
    )


def test_geometry_table_and_cost_are_the_record():
    results = read("docs/results.md")
    geometry = record("geometry.json")
    recorded = table_after(geometry["table_markdown"], "| model | source | motion |")
    keys = ("ATE m", "RPE m/frame", "RPE deg/frame", "distance ratio")
    recorded_rows = {tuple(row[k] for k in keys) for row in recorded}
    rows = table_after(results, "| model | source | ATE m | RPE m/frame |")
    assert len(rows) == 12
    for row in rows[:-1]:  # the last is constant velocity, from accuracy.json
        shown = (
            row["ATE m"].replace("**", "").split(" (")[0],
            *(row[k].replace("**", "") for k in keys[1:3]),
        )
        shown += (row["distance / truth"].replace("**", ""),)
        assert shown in recorded_rows, row
    timing = geometry["geometry_timing_ms"]
    text = " ".join(results.split())
    assert (
        f"median {timing['384x128']['median_ms']:.1f} ms per pair alone at 384×128 "
        f"(p90 {timing['384x128']['p90_ms']:.1f}) and {timing['640x192']['median_ms']:.1f} ms at 640×192"
    ) in text
    inside = [float(row["geometry ms"]) for row in recorded if row["model"] == "384x128"]
    assert f"{min(inside):.1f}–{max(inside):.1f} ms inside vo-run" in text
    assert geometry["machine"]["cpu_family_model"] == ["25", "1"] and "Zen 3 (family 25, model 1)" in text


def test_real_footage_summary_is_the_record():
    footage = record("real_footage.json")
    row = {r["run"]: r for r in table_after(read("docs/results.md"), "| footage | run | distance / truth |")}
    drives = footage["dashcam_synthetic"].values()
    for run, json_run in (
        ("`--calib` YAML, `--camera-height`", "vo-run, --calib YAML and --camera-height"),
        ("nothing given (58°, 1.35 m)", "vo-run, no calibration (default camera)"),
    ):
        ratios = [d["rows"][json_run]["distance_m"] / d["true_length_m"] for d in drives]
        digits = 3 if run.startswith("`") else 2
        assert row[run]["distance / truth"] == f"{min(ratios):.{digits}f}-{max(ratios):.{digits}f}"
        shares = [100 * d["rows"][json_run]["road_scaled_share"] for d in drives]
        shown = row[run]["moving rows ground or carried"].rstrip(" %")
        low, high = shown.split("-") if "-" in shown else (shown, shown)
        assert float(low) <= min(shares) and max(shares) <= float(high)


def test_kitti_views_rows_are_the_record():
    views = record("real_footage.json")["kitti_06_views"]
    rows = table_after(read("docs/results.md"), "| footage | run | distance / truth |")
    first = next(
        i for i, row in enumerate(rows) if row["footage"].startswith("the clip cropped to a 55° lens")
    )
    expected = [
        (
            "kitti_06_crop_55deg",
            "vo-run, nothing given (the frames alone)",
            "the frames alone (58°, 1.35 m assumed)",
        ),
        ("kitti_06_crop_55deg", "vo-run, --camera-height 1.65", "`--camera-height 1.65`"),
        (
            "kitti_06_crop_55deg",
            "vo-run, --calib calib.txt --camera-height 1.65",
            "`--calib`, `--camera-height 1.65`",
        ),
        (
            "kitti_06_pitched_8_rolled_3",
            "vo-run, --calib calib.txt --camera-height 1.65",
            "`--calib`, `--camera-height 1.65`",
        ),
    ]
    for row, (name, run, shown_run) in zip(rows[first : first + len(expected)], expected, strict=True):
        recorded = views[name]["rows"][run]
        assert row["run"] == shown_run, row
        assert row["distance / truth"] == f"{recorded['distance_ratio']:.3f}", row
        ate = f"{recorded['align_none']['ate_rmse_m']:.2f} m ({recorded['ate_none_pct_of_path']:.1f} %)"
        assert row["ATE, none"] == ate, row
        shares = f"{100 * recorded['road_scaled_share']:.0f} %"
        assert row["moving rows ground or carried"].startswith(shares), row
    assert rows[first + 3]["footage"].startswith("the clip turned 8° down and rolled 3°")


def test_batch_throughput_is_the_record():
    text = read("docs/batch.md")
    rows = table_after(text, "| run | wall s (median) |")
    recorded = record("batch.json")
    one_thread = recorded["one_worker_one_thread"]
    expected = [
        (recorded["median_wall_s"]["1"], recorded["videos_per_s"]["1"], recorded["profile"]["cpu_s"]["1"]),
        (recorded["median_wall_s"]["2"], recorded["videos_per_s"]["2"], recorded["profile"]["cpu_s"]["2"]),
        (sorted(one_thread["wall_s"])[len(one_thread["wall_s"]) // 2], None, one_thread["cpu_s"]),
    ]
    assert len(rows) == len(expected)
    for row, figures in zip(rows, expected, strict=True):
        cells = [row["wall s (median)"], row["videos/s"], row["CPU s"]]
        assert [number(cell) for cell in cells] == list(figures), row
    pairwise = recorded["speedup_pairwise"]
    assert f"gave {recorded['speedup_2_over_1']}x the throughput" in text
    assert f"pairwise {min(pairwise):.2f}-{max(pairwise):.2f}x" in text
    assert f"keeps {recorded['profile']['one_worker_cores']} of the 2 cores" in text
    assert f"two workers are {one_thread['speedup_2_over_it']:.2f}x" in text


def test_machine_table_is_each_records_machine():
    rows = table_after(read("docs/speed.md"), "| JSON | CPU | family/model |")
    assert {row["JSON"].strip("`") for row in rows} == {p.name for p in RESULTS.glob("*.json")}
    for row in rows:
        machine = record(row["JSON"].strip("`"))["machine"]
        assert row["CPU"] == machine["cpu"]
        family = machine.get("cpu_family_model")
        assert row["family/model"].split(" ")[0] == ("/".join(family) if family else "not")
        flags = [f for f in machine.get("cpu_flags", []) if f != "hypervisor"]
        assert row["CPU flags recorded"] == (", ".join(flags) if flags else "not recorded")


def test_threads_table_is_the_record():
    rows = table_after(read("docs/speed.md"), "| graph | machine | 1 thread |")
    recorded = record("threads.json")["results"]
    graphs = {
        "raft_small flow (one graph), 640×192, 6 iters": "raft_small flow",
        "DIS head, 640×192, hidden 128": "dis head (hidden 128)",
    }
    sessions = {
        "1 thread": "1 thread",
        "2 threads, spinning (onnxruntime's default)": "2 threads, spinning",
        "2 threads, sleeping (the runtime's)": "2 threads, no spinning",
    }
    assert len(rows) == 4
    for row in rows:
        for column, session in sessions.items():
            median_ms = 1000 * recorded[graphs[row["graph"]]][row["machine"]][session]["median"]
            assert row[column].replace("**", "") == f"{median_ms:.0f} ms", (
                row["graph"],
                row["machine"],
                column,
            )


def test_realtime_table_and_the_readme_speed_are_the_record():
    rows = table_after(read("docs/speed.md"), "| source | `--motion` | threads |")
    recorded = {
        (r["source"], r["motion"], r["threads"], r["precision"]): r
        for r in record("realtime.json")["results"]
    }
    assert len(rows) == 8
    for row in rows:
        source = "dash" if row["source"].startswith("dash video") else "kitti_clip"
        auto, fp32 = (recorded[source, row["`--motion`"], int(row["threads"]), p] for p in ("auto", "fp32"))
        fps = [f"{r['fps_median']:.1f} ({r['fps_best']:.1f})" for r in (auto, fp32)]
        assert row["fps"].replace("**", "").split(" / ") == fps, (source, row["`--motion`"], row["threads"])
        for stage in ("preprocess", "flow", "head", "geometry"):
            if row[stage] != "–":
                shown = row[stage].replace("**", "").split(" / ")
                assert shown == [f"{r['stage_ms_median'][stage]:.2f}" for r in (auto, fp32)], (source, stage)
    default = recorded["dash", "hybrid", 2, "auto"]
    assert f"dash video at {default['fps_median']:.1f} fps (median) on 2 threads" in " ".join(
        read("README.md").split()
    )


def test_int8_accuracy_table_is_the_record():
    rows = table_after(read("docs/speed.md"), "| sequence | model | t_rel % |")
    recorded = record("int8_accuracy.json")["results"]
    sequences = {"h07": "data/h07", "h10": "data/h10", "kitti_06": "kitti_clip/06"}
    models = {
        "fp32 head": "fp32",
        "int8 head": "int8",
        "fp32, hybrid": "fp32 hybrid",
        "int8, hybrid": "int8 hybrid",
    }
    columns = {
        "t_rel %": ("none", "t_rel_pct"),
        "r_rel deg/100 m": ("none", "r_rel_deg_per_100m"),
        "ATE m (none)": ("none", "ate_rmse_m"),
        "ATE m (sim3)": ("sim3", "ate_rmse_m"),
        "RPE m": ("none", "rpe_trans_m"),
        "RPE deg": ("none", "rpe_rot_deg"),
    }
    assert len(rows) == 18
    for row in rows:
        model = row["model"].replace("**", "")
        scores = recorded[sequences[sequence_by_number(row)]][models.get(model, model)]
        for column, (align, key) in columns.items():
            value = scores[align][key]
            assert_same(
                row[column],
                "null" if value is None else f"{value:.6f}",
                f"{row['sequence']} {model} {column}",
            )


def test_dis_end_to_end_table_is_the_record():
    rows = table_after(read("docs/speed.md"), "| head | source | threads | fps | decode |")
    recorded = record("dis_fps.json")["results"]
    models = {"fp32": "640x192_h128", "int8": "640x192_h128_int8"}
    sources = {
        "synthetic mp4 (100 frames)": "synthetic_mp4",
        "synthetic KITTI folder": "synthetic_kitti",
        "real KITTI 06 clip (51 frames)": "kitti_06",
    }
    assert len(rows) == len(recorded) == 12
    for row in rows:
        run = recorded[f"{models[row['head'].strip('*')]}/{sources[row['source']]}/threads{row['threads']}"]
        assert row["fps"] == f"{run['fps']:.1f}", row
        for stage, ms in run["stage_ms"].items():
            assert row["head 2" if stage == "head" else stage] == f"{ms:.1f} ms", (row, stage)


def test_flow_cache_table_is_the_record():
    rows = table_after(read("docs/speed.md"), "| backend | epoch, warm cache |")
    recorded = {**record("flow_cache.json")["results"], **record("flow_cache_raft_large.json")["results"]}
    backends = {
        "DIS medium": "dis",
        "raft_small, 6 iters": "raft_small",
        "raft_large, 12 iters": "raft_large",
    }
    assert [row["backend"] for row in rows] == list(backends)
    for row in rows:
        epochs = recorded[backends[row["backend"]]]["epoch_s"]
        warm, cold = epochs["warm_cache"]["median"], epochs["no_cache"]["median"]
        assert [row["epoch, warm cache"], row["epoch, recomputing flow"], row["speed-up"]] == [
            f"{warm:.1f} s",
            f"{cold:.1f} s",
            f"{cold / warm:.1f}×",
        ]


def assert_numbers(cell: str, expected: list[float], where: str) -> None:
    """Every number in ``cell`` is the expected one, to the digits the cell shows."""
    shown = re.findall(r"-?\d+(?:\.(\d+))?", cell)
    values = [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?", cell)]
    assert len(values) == len(expected), f"{where}: {cell!r}"
    for value, digits, want in zip(values, shown, expected, strict=True):
        assert abs(value - want) <= 0.5 * 10 ** -len(digits) + 1e-9, f"{where}: {cell!r} against {expected}"


def test_runtime_against_pytorch_table_is_the_record():
    rows = table_after(read("docs/speed.md"), "| backend (head) | ORT flow |")
    recorded = record("runtime_vs_torch.json")["results"]
    assert [row["backend (head)"].split(",")[0].split(" ")[0] for row in rows] == [
        "raft_small",
        "raft_large",
        "DIS",
    ]
    for row, key in zip(rows, ("raft_small/cpu", "raft_large/cpu", "dis/cpu"), strict=True):
        run = recorded[key]
        ort, int8, torch, passive = (
            run[s] for s in ("onnxruntime", "onnxruntime_int8", "torch", "torch_passive")
        )
        ms = lambda side, part: 1000 * side[part]["median"]  # noqa: E731
        expected = {
            "ORT flow": [ms(ort, "flow_s")],
            "ORT head fp32 / int8": [ms(ort, "head_s"), ms(int8, "head_s")],
            "ORT fps fp32 / int8": [ort["fps"], int8["fps"]],
            "PyTorch flow": [ms(torch, "flow_s"), ms(passive, "flow_s")],
            "PyTorch head": [ms(torch, "head_s"), ms(passive, "head_s")],
            "PyTorch fps": [torch["fps"], passive["fps"]],
            "ORT/PyTorch fps, fp32 head": [ort["fps"] / torch["fps"], ort["fps"] / passive["fps"]],
            "int8 head": [int8["fps"] / torch["fps"], int8["fps"] / passive["fps"]],
        }
        for column, values in expected.items():
            assert_numbers(row[column], values, f"{key} {column}")


def test_encoder_cache_table_is_the_record():
    rows = table_after(read("docs/speed.md"), "| model | one flow graph | split graphs |")
    recorded = record("encoder_cache.json")["results"]
    assert [row["model"].split(",")[0] for row in rows] == list(recorded)
    for row, run in zip(rows, recorded.values(), strict=True):
        expected = {
            "one flow graph": [1000 * run["unsplit_flow_s"]["median"]],
            "split graphs": [1000 * run["split_flow_s"]["median"]],
            "speed-up, median of per-round ratios": [run["speedup_median_of_ratios"]],
            "saving": [100 * run["saving_fraction"]],
            "flows differ by": [run["max_abs_flow_difference_px"]],
        }
        for column, values in expected.items():
            assert_numbers(row[column], values, f"{row['model']} {column}")


def test_dis_profile_table_is_the_record():
    rows = {row["stage (640×192)"]: row for row in table_after(read("docs/speed.md"), "| stage (640×192) |")}
    profile = record("dis_profile.json")
    ms = {name: part["ms"] for name, part in profile["results"].items()}
    kernels = profile["head_kernel_ms_by_operator"]
    dis = "DIS ultrafast / fast / medium (OpenCV threads)"
    expected = {
        ("decode (1241×376 gray PNG)", "1 thread"): [ms["decode png"]],
        ("preprocess", "1 thread"): [ms["preprocess"]],
        (dis, "1 thread"): [ms[f"DIS {p}, 1 OpenCV threads"] for p in ("ultrafast", "fast", "medium")],
        (dis, "2 threads"): [ms[f"DIS {p}, 2 OpenCV threads"] for p in ("ultrafast", "fast", "medium")],
        ("head fp32 (onnxruntime threads)", "1 thread"): [ms["head fp32, 1 onnxruntime threads"]],
        ("head int8 (conv 2–5 int8)", "1 thread"): [ms["head int8, 1 onnxruntime threads"]],
    }
    for (stage, column), values in expected.items():
        assert_numbers(rows[stage][column], values, f"{stage} {column}")
    fp32_2 = kernels["head fp32, 2 onnxruntime threads"]
    int8_2 = kernels["head int8, 2 onnxruntime threads"]
    assert_numbers(
        rows["head fp32 (onnxruntime threads)"]["2 threads"],
        [ms["head fp32, 2 onnxruntime threads"], fp32_2["Conv"], fp32_2["LSTM"]],
        "head fp32 2 threads",
    )
    assert_numbers(
        rows["head int8 (conv 2–5 int8)"]["2 threads"].replace("conv 1 ", "conv_one "),
        [ms["head int8, 2 onnxruntime threads"], int8_2["QLinearConv"], int8_2["LSTM"], int8_2["Conv"]],
        "head int8 2 threads",
    )


def test_memory_table_is_the_record():
    rows = table_after(read("docs/speed.md"), "| source | peak RSS, 300 frames |")
    recorded = record("memory.json")["results"]
    keys = {"KITTI-layout image folder": "kitti_folder", "mp4 video": "video"}
    assert [row["source"] for row in rows] == list(keys)
    for row in rows:
        run = recorded[keys[row["source"]]]
        assert row["peak RSS, 300 frames"] == f"{run['peak_rss_mib']['300']:.1f} MiB"
        assert row["peak RSS, 3000 frames"] == f"{run['peak_rss_mib']['3000']:.1f} MiB"
        assert row["growth"] == f"{run['growth_mib']:.2f} MiB ({run['growth_pct']:.2f} %)"


def test_road_flow_table_is_the_record():
    rows = table_after(read("docs/results.md"), "| road | pairs | step m (median) |")
    recorded = record("road_flow.json")["results"]
    roads = [("real KITTI 06 clip", recorded["real"])]
    drive = re.compile(r"t\d\d_\d{4}")
    roads += [("synthetic " + drive.search(r["source"])[0], r) for r in recorded["synthetic"]]
    assert [row["road"] for row in rows] == [name for name, _ in roads]
    for row, (_, road) in zip(rows, roads, strict=True):
        low, high = road["dis_over_true_p25_p75"]
        assert [
            row["pairs"],
            row["step m (median)"],
            row["DIS ÷ true road flow (median)"],
            row["p25-p75"],
        ] == [
            str(road["pairs"]),
            f"{road['step_m_median']:.2f}",
            f"{road['dis_over_true_median']:.3f}",
            f"{low:.3f}-{high:.3f}",
        ]


def links(page: Path) -> list[str]:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    return re.findall(r"\]\(([^)\s]+)\)", text)


def anchors(page: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    headings = re.findall(r"^#+ (.+)$", re.sub(r"```.*?```", "", page.read_text(), flags=re.S), re.M)
    return {re.sub(r"[^\w\- ]", "", h.lower()).replace(" ", "-") for h in headings}


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_links_resolve(page):
    for link in links(page):
        if re.match(r"[a-z]+://", link):
            continue
        target, _, anchor = link.partition("#")
        path = (page.parent / target).resolve() if target else page
        assert path.exists(), f"{page.name}: {link}"
        if anchor and path.suffix == ".md":
            assert anchor in anchors(path), f"{page.name}: {link}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_the_code_named_exists(page):
    # `runtime/motion/road.py`, `runtime/poses/records.PairDiagnostics`: the file, and the name in it.
    for path in re.findall(
        r"`((?:runtime|training|export|bench|docs|tests|models)/[\w./-]+)`", page.read_text()
    ):
        path = path.rstrip("/")
        if (REPO / path).exists() or "NAME" in path or path.startswith("models/default"):
            continue
        module, _, name = path.rpartition(".")
        source = REPO / f"{module}.py"
        assert source.is_file() and re.search(rf"^(class|def) {name}\b", source.read_text(), re.M), (
            f"{page.name}: {path}"
        )


@pytest.mark.parametrize("script", sorted((REPO / "bench").glob("*.py")), ids=lambda p: p.name)
def test_no_bench_writes_a_committed_record_by_default(script):
    # A record in bench/results changes only when someone names it with --out.
    assert re.search(r'Path\(\s*"bench/results', script.read_text()) is None, script.name


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_bench_commands_shown_leave_the_records_alone(page):
    text = " ".join(page.read_text().split())
    for script, arguments in re.findall(r"python bench/(\w+)\.py([^`]*)`", text):
        out = re.search(r"--out (\S+)", arguments)
        if out:
            assert out[1].startswith("build/"), f"{page.name}: bench/{script}.py --out {out[1]}"
        else:
            # No --out: the bench must not default to a committed record.
            default = re.search(r'Path\(\s*"bench/results', read(f"bench/{script}.py"))
            assert default is None, f"{page.name}: bench/{script}.py writes bench/results by default"
