# Every target creates .venv when it is missing, so a fresh clone needs no other step.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The real KITTI frames beside the checkout (never copied into it); tests needing them skip, with the reason,
# where they are absent, and fail in CI.
TADP_KITTI_DIR ?= $(if $(wildcard ../shared/data/kitti/velodyne),$(abspath ../shared/data/kitti))
export TADP_KITTI_DIR

.PHONY: setup test export parity serve bench train card adapt synthetic-data adapt-frames

PRESET ?= tadp_lite_kitti_car
ONNX := artifacts/$(PRESET).onnx
INT8 := artifacts/$(PRESET).int8.onnx

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first and pinned: the CPU wheel comes from local disk, any other spec pulls a CUDA build.
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev,openvino,ray,ros,rerun]'
	touch $(STAMP)

setup: $(STAMP)

# Test modules spread over TEST_WORKERS processes (pytest-xdist), each module whole in one of them: its
# module-scoped fixtures (exported files) are built once. TEST_WORKERS=0 runs them in this process.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

$(ONNX): $(STAMP)
	$(BIN)/tadp export --preset $(PRESET) --out $(ONNX)

export: $(STAMP)
	$(BIN)/tadp export --preset $(PRESET) --out $(ONNX)

parity: $(ONNX)
	$(BIN)/tadp parity --onnx $(ONNX) --report artifacts/parity-$(PRESET).json

serve: $(ONNX)
	$(BIN)/tadp serve --onnx $(ONNX)

# The shipped preset and the paper's, side by side (the paper's with untrained weights: timing only); then
# OpenPCDet's own PointPillars and SECOND configs where they are beside the checkout (untrained: timing only).
BENCH_PRESETS ?= tadp_lite_kitti_car tadp_kitti_car
OPENPCDET_CFGS := $(abspath ../shared/reference/openpcdet/cfgs/kitti_models)
BENCH_OPENPCDET ?= $(wildcard $(OPENPCDET_CFGS)/pointpillar.yaml $(OPENPCDET_CFGS)/second.yaml)
bench: $(STAMP)
	$(BIN)/tadp bench $(foreach p,$(BENCH_PRESETS),--preset $(p)) $(foreach c,$(BENCH_OPENPCDET),--openpcdet-config $(c)) \
	  --repeat 3 --requests 5 \
	  --json artifacts/bench.json --markdown artifacts/bench.md --page docs/performance.md

# The real labelled adaptation frames beside the checkout (never the test frames, never copied into it).
TADP_ADAPT_DIR ?= $(if $(wildcard ../shared/data/kitti_adapt/velodyne),$(abspath ../shared/data/kitti_adapt))
export TADP_ADAPT_DIR

# The shipped checkpoint's recipe (docs/training.md): the synthetic base model (checkpoints/$(PRESET).synthetic.*)
# fine-tuned with the adaptation frames as backgrounds and as an object bank, for TRAIN_STEPS steps; the last step
# ships (nothing is picked). It resumes from runs/$(PRESET)/last.safetensors (weights, optimizer moments, position
# in the epoch), so it can be run in parts; a fresh checkout goes on from the committed checkpoint.
TRAIN_MINUTES ?= 600
TRAIN_STEPS ?= 500
# auto: bf16 where the CPU has native bf16 (AMX, AVX-512 BF16), else f32 (emulated bf16 is ~5x slower).
TRAIN_PRECISION ?= auto
BASE_CHECKPOINT := checkpoints/$(PRESET).synthetic.safetensors
FINE_TUNE = --preset $(PRESET) --data runs/synth/train --epochs 100 --max-steps $(TRAIN_STEPS) --threads 1 \
  --precision $(TRAIN_PRECISION) --lr 0.0002 --seed 1 --gt-sampling 15 --object-dropout 0.5 \
  --real $(TADP_ADAPT_DIR) --real-share 0.3 --bank-cars 3 --bank-negatives 2 --init $(BASE_CHECKPOINT) \
  --max-minutes $(TRAIN_MINUTES)
# The two folds of the adaptation frames: each fold model trains on one half and scores the other.
FOLD_A_TRAIN := 000134,000217
FOLD_A_HELD := 000142,000076
FOLD_B_TRAIN := 000142,000076
FOLD_B_HELD := 000134,000217

synthetic-data: $(STAMP)
	$(BIN)/tadp synth --out runs/synth/val --frames 200 --seed 100000 --keep-current
	$(BIN)/tadp synth --out runs/synth/train --frames 800 --seed 0 --keep-current

adapt-frames:
	@test -n "$(TADP_ADAPT_DIR)" || (echo "needs the adaptation frames: set TADP_ADAPT_DIR" >&2 && exit 1)

train: synthetic-data adapt-frames
	test -f runs/$(PRESET)/last.safetensors || ! test -f checkpoints/$(PRESET).optim.safetensors || \
	  (mkdir -p runs/$(PRESET) && cp checkpoints/$(PRESET).safetensors runs/$(PRESET)/last.safetensors && \
	   cp checkpoints/$(PRESET).optim.safetensors runs/$(PRESET)/last.optim.safetensors && \
	   cp checkpoints/$(PRESET).training.json runs/$(PRESET)/last.json)
	$(BIN)/tadp train --out runs/$(PRESET) $(FINE_TUNE) --resume
	# The last step ships: weights, optimizer moments and record become the committed checkpoint (calibrate it
	# again with `make adapt`).
	cp runs/$(PRESET)/last.safetensors checkpoints/$(PRESET).safetensors
	cp runs/$(PRESET)/last.optim.safetensors checkpoints/$(PRESET).optim.safetensors
	cp runs/$(PRESET)/last.json checkpoints/$(PRESET).training.json

# The score map and the operating threshold: two fold models (the recipe above, each without half the adaptation
# frames) score the frames they never saw; `tadp calibrate` fits both on those and the synthetic split and records
# them in the shipped checkpoint and file.
adapt: synthetic-data adapt-frames
	$(BIN)/tadp train --out runs/adapt/fold-a $(FINE_TUNE) --real-frames $(FOLD_A_TRAIN) --resume
	$(BIN)/tadp train --out runs/adapt/fold-b $(FINE_TUNE) --real-frames $(FOLD_B_TRAIN) --resume
	$(BIN)/tadp export --preset $(PRESET) --checkpoint runs/adapt/fold-a/last.safetensors --out runs/adapt/fold-a.onnx
	$(BIN)/tadp export --preset $(PRESET) --checkpoint runs/adapt/fold-b/last.safetensors --out runs/adapt/fold-b.onnx
	$(BIN)/tadp export --preset $(PRESET) --out $(ONNX)
	$(BIN)/tadp calibrate --onnx $(ONNX) --synthetic runs/synth/val --real $(TADP_ADAPT_DIR) \
	  --fold runs/adapt/fold-a.onnx=$(FOLD_A_HELD) --fold runs/adapt/fold-b.onnx=$(FOLD_B_HELD) \
	  --record-in-checkpoint checkpoints/$(PRESET).safetensors --json runs/adapt/calibration.json

# The model card's figures: the shipped file on the held-out synthetic split and on the real KITTI frames. Four
# more held-out splits (seeds of their own, read by nothing else) give each runtime x precision's AP40 on every
# split, their mean and pooled: where one split's last recall point falls differs from split to split.
HELD_OUT_SEEDS ?= 200000 210000 220000 230000
card: $(ONNX)
	$(BIN)/tadp synth --out runs/synth/val --frames 200 --seed 100000 --keep-current
	$(foreach s,$(HELD_OUT_SEEDS),$(BIN)/tadp synth --out runs/synth/held-out-$(s) --frames 200 --seed $(s) --keep-current &&) true
	$(BIN)/tadp detect runs/synth/val/velodyne/*.bin --onnx $(ONNX) --kitti-labels runs/card/val \
	  --calib runs/synth/val/calib --json runs/card/val.json
	$(BIN)/tadp eval --gt runs/synth/val --pred runs/card/val --json runs/card/val-eval.json
	$(BIN)/tadp detect $(TADP_KITTI_DIR)/velodyne/*.bin --onnx $(ONNX) --kitti-labels runs/card/kitti \
	  --calib $(TADP_KITTI_DIR)/calib --json runs/card/kitti.json --png runs/card/png --labels $(TADP_KITTI_DIR)/label_2
	$(BIN)/tadp eval --gt $(TADP_KITTI_DIR) --pred runs/card/kitti --json runs/card/kitti-eval.json
	$(BIN)/tadp export --preset $(PRESET) --precision int8 $(if $(TADP_ADAPT_DIR),--calibration-real $(TADP_ADAPT_DIR)) --out $(INT8)
	$(BIN)/tadp accuracy --onnx $(ONNX) --int8 $(INT8) --val runs/synth/val \
	  $(foreach s,$(HELD_OUT_SEEDS),--val runs/synth/held-out-$(s)) --json runs/card/accuracy.json \
	  --markdown runs/card/accuracy.md
	$(BIN)/tadp card --runs runs/card --onnx $(ONNX) --preset $(PRESET) --out docs/model-card.md
