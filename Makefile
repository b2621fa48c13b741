# taxpose: common jobs. `make help` lists them.
PYTHON ?= python
DATA ?= data/train.h5
OUT ?= runs/default
MODEL ?= $(OUT)/model.pt
ACTION ?= action.ply
ANCHOR ?= anchor.ply
POSE ?= pose.json
SET ?=

.PHONY: help install test bench train predict clean

help:
	@echo "make install                         install taxpose (CPU torch 2.13.0) and test tools"
	@echo "make test                            run the test suite (~1 min on 2 cores)"
	@echo "make bench                           time planning, a training step and a prediction (fp32, bf16)"
	@echo "make train DATA=x.h5 OUT=runs/x      train a model (SET='--set train.steps=100')"
	@echo "make predict ACTION=a.ply ANCHOR=b.ply MODEL=m.pt POSE=pose.json"

install:
	$(PYTHON) -m pip install -q torch==2.13.0
	$(PYTHON) -m pip install -q -e ".[test]"

test:
	$(PYTHON) -m pytest -q

# planning speed first, so the last line is the model's `bench: train_step_s=... infer_ms=... peak_rss_mb=...`
bench:
	$(PYTHON) -m taxpose_cli.bench_plan
	$(PYTHON) -m taxpose_cli.bench

# Pipeline targets: files are targets, so `make` redoes only what is out of date.
train: $(MODEL)
$(MODEL): $(DATA)
	taxpose train $(DATA) -o $(OUT) $(SET) $(if $(wildcard $(OUT)/checkpoints/last.pt),--resume,)

predict: $(POSE)
$(POSE): $(ACTION) $(ANCHOR) $(MODEL)
	taxpose predict $(ACTION) $(ANCHOR) -m $(MODEL) -o $(POSE)

clean:
	rm -rf .pytest_cache build *.egg-info
