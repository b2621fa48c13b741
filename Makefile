# taxpose: common jobs. `make help` lists them.
PYTHON ?= python
DATA ?= data/train.h5
OUT ?= runs/default
MODEL ?= $(OUT)/model.pt
ACTION ?= action.ply
ANCHOR ?= anchor.ply
POSE ?= pose.json
SET ?=

.PHONY: help install test demo bench train predict reproduce-ndf clean

help:
	@echo "make install                         install taxpose (CPU torch 2.13.0) and test tools"
	@echo "make demo                            the main job: install, then a small mug-hanging set, the shipped"
	@echo "                                     models' poses on it, 5 benchmark trials, a table and pictures"
	@echo "make test                            run the test suite (~1.5 min on 2 cores)"
	@echo "make reproduce-ndf                   NDF mug: demos, both models (~70 min each), 100-trial evals"
	@echo "make bench                           time planning, a training step and a prediction (fp32, bf16)"
	@echo "make train DATA=x.h5 OUT=runs/x      train a model (SET='--set train.steps=100')"
	@echo "make predict ACTION=a.ply ANCHOR=b.ply MODEL=m.pt POSE=pose.json"

install:
	$(PYTHON) -m pip install -q torch==2.13.0
	$(PYTHON) -m pip install -q -e ".[test]"

test:
	$(PYTHON) -m pytest -q

# The main job on a built-in default: a fresh mug-hanging set on unseen mugs (3 physics-checked demos),
# then 5 trials of the NDF benchmark with the shipped grasp and place models: a Rich table,
# results.json and a picture per trial (like the paper's Figure 9) in $(DEMO)/.
DEMO ?= runs/demo
demo: install
	taxpose data generate ndf --object mug --phase place --split test -n 3 --seed 7 -o $(DEMO)/mug_place.h5
	taxpose data info $(DEMO)/mug_place.h5
	taxpose eval ndf --object mug --pose upright --trials 5 --seed 7 --render $(DEMO)/render -o $(DEMO)/results.json

# NDF mug (Table 8): 10 training demos per phase, 8 validation demos on the unseen test mugs, a model
# per phase at the budget settings below (512 points per object, 3000 steps: ~70 min each on 2 cores),
# the shipped float16 copies, and 100-trial evaluations upright and arbitrary.
NDF_SET ?= --set sample.num_points=512 --set train.steps=3000 --set train.checkpoint_every=100 \
	--set train.val_every=250 --set train.val_samples=16
NDF_RESULTS = results/ndf_mug_upright.json results/ndf_mug_arbitrary.json
reproduce-ndf: $(NDF_RESULTS)
.SECONDARY:  # keep the datasets, runs and models made on the way

data/ndf/mug_%_val.h5:
	taxpose data generate ndf --object mug --phase $* --split test -n 8 --seed 1 -o $@
data/ndf/mug_%.h5:
	taxpose data generate ndf --object mug --phase $* -n 10 --seed 0 -o $@
runs/mug_%/model.pt: data/ndf/mug_%.h5 data/ndf/mug_%_val.h5
	OMP_NUM_THREADS=$${OMP_NUM_THREADS:-2} taxpose train data/ndf/mug_$*.h5 --val data/ndf/mug_$*_val.h5 \
	-o runs/mug_$* $(NDF_SET) $(if $(wildcard runs/mug_$*/checkpoints/last.pt),--resume,)
data/models/ndf_mug_%.pt: runs/mug_%/model.pt
	taxpose export $< -o $@
results/ndf_mug_%.json: data/models/ndf_mug_grasp.pt data/models/ndf_mug_place.pt
	taxpose eval ndf --object mug --pose $* --trials 100 --seed 0 --workers 2 -o $@

clean:
	rm -rf .pytest_cache build *.egg-info
