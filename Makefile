# The README's two commands: `make demo` (set up and run the main job) and `make test`.
# Both create their own virtual environment from pyproject.toml on first use and reuse it after;
# the demo's stages are file targets, so a second run reuses the data, flow cache, model and outputs.

PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.deepvo-installed

DEMO ?= build/demo
DATA := $(DEMO)/data
RUN := $(DEMO)/run
# The demo's model stays in its build folder: in models/default it would shadow the shipped model.
MODEL ?= $(DEMO)/model
OUT := $(DEMO)/out
TEST_SEQ := 04
FRAMES ?= 200
# Extra vo-train flags, e.g. TRAIN_FLAGS='--max-epochs 2' for a quick smoke run.
TRAIN_FLAGS ?=
# KITTI 05's map origin and heading, as in the seed tutorial, so the GeoJSON lands on real streets.
ORIGIN := 49.049526,8.396598
HEADING := 350

.PHONY: demo test test-fast lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

# Everything, with the 15 slowest tests listed at the end.
test: $(STAMP)
	$(BIN)/python -m pytest -q --durations=15
	DEEPVO_BLOCK_TORCH=1 $(BIN)/python -m pytest -q tests/runtime

# The edit-test loop: everything but the tests marked slow.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

# 1. Synthetic KITTI-format data: training 00-02, validation 03, held-out 04 (with a video).
$(DATA)/.done: $(STAMP)
	$(BIN)/vo-synth $(DATA) --sequences 00,01,02,03,$(TEST_SEQ) --frames $(FRAMES) --seed 0 --width 384 --height 128 --video
	touch $@

# 2. Train the quickstart preset (DIS flow, small head) with a flow cache.
$(RUN)/best.pt: $(DATA)/.done models/presets/quickstart.json
	$(BIN)/vo-train --data $(DATA) --preset quickstart --cache-dir $(DEMO)/cache --out $(RUN) $(TRAIN_FLAGS)

# 3. Export to ONNX and refuse a graph that disagrees with PyTorch.
$(MODEL)/manifest.json: $(RUN)/best.pt
	$(BIN)/vo-export $(RUN) --out $(MODEL) --check-parity

# 4. The torch-free runtime on the held-out video, with its map (04.html) and run plot: the trained
#    DeepVO head alone (--motion deepvo), the model this demo trains; vo-run's default, hybrid, adds
#    the essential matrix and the ground plane.
$(OUT)/$(TEST_SEQ).kitti.txt: $(MODEL)/manifest.json
	$(BIN)/vo-run $(DATA)/videos/$(TEST_SEQ).mp4 --model $(MODEL) --motion deepvo --out $(OUT)/$(TEST_SEQ) --origin $(ORIGIN) --heading $(HEADING) \
		--plot $(OUT)/$(TEST_SEQ).run.png

# 5. Score it against its ground truth and against the two baselines.
demo: $(OUT)/$(TEST_SEQ).kitti.txt
	$(BIN)/vo-eval --gt $(DATA)/poses/$(TEST_SEQ).txt --pred $(OUT)/$(TEST_SEQ).kitti.txt \
		--baselines-from $(DATA)/poses/00.txt --baselines-from $(DATA)/poses/01.txt --baselines-from $(DATA)/poses/02.txt \
		--plot $(OUT)/$(TEST_SEQ).png --json $(OUT)/$(TEST_SEQ).eval.json
	@echo
	@echo "trajectory: $(OUT)/$(TEST_SEQ).csv  $(OUT)/$(TEST_SEQ).geojson  $(OUT)/$(TEST_SEQ).kitti.txt  $(OUT)/$(TEST_SEQ).tum.txt"
	@echo "look at it: $(OUT)/$(TEST_SEQ).html (map)  $(OUT)/$(TEST_SEQ).run.png (run plot)"
	@echo "plot:       $(OUT)/$(TEST_SEQ).png (against ground truth)   metrics: $(OUT)/$(TEST_SEQ).eval.json"
	@echo "model:      $(MODEL) (pass --model $(MODEL); a bare vo-run VIDEO.mp4 uses the shipped model)"

clean:
	rm -rf build
